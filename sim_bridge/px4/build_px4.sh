#!/usr/bin/env bash
# Build PX4 v1.15.2 SITL (px4_sitl_default) for snamd's PX4-in-the-loop tests and demo.
#
#   sim_bridge/px4/build_px4.sh                 # clone from GitHub (needs network)
#   sim_bridge/px4/build_px4.sh --mirrors DIR   # from bare git dirs DIR/<owner>+<name>/repo
#   options: --fresh-source (export the tree again), --source-only, -j N (default 2)
#
# Everything lands under $SNAMD_PX4_HOME (default ~/.cache/snamd/px4):
#   git/<name>.git          bare clones (GitHub mode only)
#   src/                    the source tree: pinned superproject + the five submodules the
#                           SITL build needs, each a git repository of its own (the build's
#                           stamp rules need <submodule>/.git; PX4 reads its version from a
#                           tag v1.15.2 with `git describe`)
#   venv/                   the Python build dependencies (empy 3, not 4)
#   build/px4_sitl_default  the build: bin/px4 and etc/  (what SNAMD_PX4 points at)
#
# The superproject's commit is checked against the pin below; a snapshot's missing blobs are
# listed first and left out (`git archive` of a tree with a missing blob stops part-way
# without an error). The board config turns off the two modules whose sources are absent.
# docs/px4-sitl.md tells the whole story.
set -euo pipefail

PX4_VERSION_TAG=v1.15.2
PX4_COMMIT=4817c0618a1286846116e90c6eb8919efaa013cf   # upstream v1.15.2
# path in the tree | GitHub owner/name | pinned commit (the superproject's gitlinks)
SUBMODULES=(
  "src/modules/mavlink/mavlink|mavlink/mavlink|a3558d6b335d930fc01816fd168d16b3f38ed434"
  "src/modules/mavlink/mavlink/pymavlink|ArduPilot/pymavlink|f4e45e4ce2ecb84a9d6aaf1cbed84e2fe1535312"
  "src/drivers/gps/devices|PX4/PX4-GPSDrivers|17c0e2bfad1e544c4b11329c742630a765c7537f"
  "src/lib/events/libevents|mavlink/libevents|59f7f5c0ec2e76fadbc1dc40cc0705d614472edc"
  "src/lib/heatshrink/heatshrink|PX4/heatshrink|052e6de72f67f1777198bce98f3de62f7f3c16a0"
)
# Upstream PX4 for a normal clone; the fork aviant-tech/PX4-Autopilot holds the same commit.
SUPER_REPO=${SNAMD_PX4_SUPER_REPO:-PX4/PX4-Autopilot}
MIRROR_SUPER_REPOS=("aviant-tech/PX4-Autopilot" "PX4/PX4-Autopilot")

HOME_DIR=${SNAMD_PX4_HOME:-$HOME/.cache/snamd/px4}
SRC=$HOME_DIR/src
VENV=$HOME_DIR/venv
BUILD=$HOME_DIR/build/px4_sitl_default
JOBS=${SNAMD_PX4_JOBS:-2}
MIRRORS=""
FORCE_SOURCE=0
SOURCE_ONLY=0

usage() { sed -n '2,7p' "$0" | sed 's/^# \{0,1\}//'; exit "${1:-0}"; }
while [[ $# -gt 0 ]]; do
  case $1 in
    --mirrors) MIRRORS=$2; shift 2 ;;
    --fresh-source) FORCE_SOURCE=1; shift ;;
    --source-only) SOURCE_ONLY=1; shift ;;
    -j) JOBS=$2; shift 2 ;;
    -h|--help) usage 0 ;;
    *) echo "build_px4.sh: unknown argument $1" >&2; usage 2 ;;
  esac
done

log() { echo "build_px4: $*" >&2; }
G() { git -c user.name=snamd -c user.email=snamd@localhost -c init.defaultBranch=main "$@"; }

# The git dir that holds owner/name: a mirror snapshot, or a bare clone made here.
git_dir_of() {
  local repo=$1 commit=$2 dir
  if [[ -n $MIRRORS ]]; then
    dir=$MIRRORS/${repo/\//+}/repo
    [[ -d $dir ]] || { log "no mirror of $repo at $dir"; return 1; }
  else
    dir=$HOME_DIR/git/${repo//\//+}.git
    if [[ ! -d $dir ]]; then
      log "cloning $repo"
      git clone --bare --quiet "https://github.com/$repo.git" "$dir"
    fi
  fi
  git -C "$dir" cat-file -e "$commit^{commit}" 2>/dev/null || { log "$repo lacks $commit"; return 1; }
  echo "$dir"
}

# Export commit's tree of a git dir into dest, leaving out blobs the snapshot lacks.
export_tree() {
  local gitdir=$1 commit=$2 dest=$3 listing missing path excludes=()
  listing=$(git -C "$gitdir" ls-tree -r "$commit")
  missing=$(awk '$2 == "blob" {print $3}' <<<"$listing" \
    | git -C "$gitdir" cat-file --batch-check | awk '$2 == "missing" {print $1}')
  if [[ -n $missing ]]; then
    while IFS= read -r path; do
      log "  missing in snapshot, left out: $path"
      excludes+=(":(exclude)$path")
    done < <(awk 'NR == FNR {m[$1]; next} ($3 in m) {sub(/^[^\t]*\t/, ""); print}' \
               <(echo "$missing") <(echo "$listing"))
  fi
  mkdir -p "$dest"
  # git archive still names each excluded missing blob on stderr ("invalid object"): noise.
  git -C "$gitdir" archive --format=tar "$commit" -- . "${excludes[@]}" \
    2> >(grep -v '^error: invalid object' >&2) | tar -x -C "$dest"
}

# A git repository of the exported files, one commit, optionally tagged.
commit_tree() {
  local dir=$1 tag=${2:-}
  G -C "$dir" init --quiet
  G -C "$dir" add -A . 2>/dev/null
  G -C "$dir" commit --quiet --no-verify -m "snamd export" >/dev/null
  [[ -z $tag ]] || G -C "$dir" tag "$tag"
}

get_source() {
  local super_dir="" r
  if [[ -n $MIRRORS ]]; then
    for r in "${MIRROR_SUPER_REPOS[@]}"; do
      super_dir=$(git_dir_of "$r" "$PX4_COMMIT" 2>/dev/null) && break || super_dir=""
    done
    [[ -n $super_dir ]] || { log "no mirror of PX4 holds $PX4_COMMIT"; exit 1; }
  else
    super_dir=$(git_dir_of "$SUPER_REPO" "$PX4_COMMIT")
  fi
  [[ $(git -C "$super_dir" rev-parse "$PX4_COMMIT^{commit}") == "$PX4_COMMIT" ]] \
    || { log "commit check failed"; exit 1; }
  rm -rf "$SRC.tmp"
  log "exporting PX4 $PX4_COMMIT from $super_dir"
  export_tree "$super_dir" "$PX4_COMMIT" "$SRC.tmp"
  local entry path repo commit pinned
  for entry in "${SUBMODULES[@]}"; do
    IFS='|' read -r path repo commit <<<"$entry"
    log "exporting $repo $commit -> $path"
    export_tree "$(git_dir_of "$repo" "$commit")" "$commit" "$SRC.tmp/$path"
  done
  # Each submodule a repository of its own, innermost (longest path) first; then the
  # superproject, after the board config change, so `git describe` reads a clean v1.15.2.
  while IFS= read -r path; do
    commit_tree "$SRC.tmp/$path"
  done < <(for entry in "${SUBMODULES[@]}"; do echo "${entry%%|*}"; done | awk '{print length, $0}' | sort -rn | cut -d' ' -f2-)
  configure_board "$SRC.tmp/boards/px4/sitl/default.px4board"
  commit_tree "$SRC.tmp" "$PX4_VERSION_TAG"
  pinned=$(git -C "$super_dir" ls-tree "$PX4_COMMIT" src/modules/mavlink/mavlink | awk '{print $3}')
  [[ $pinned == a3558d6b335d930fc01816fd168d16b3f38ed434 ]] || { log "mavlink pin differs: $pinned"; exit 1; }
  rm -rf "$SRC" && mv "$SRC.tmp" "$SRC"
}

# Modules whose sources the SITL build cannot have: gyro_fft (a CMSIS file missing from the
# snapshots) and the uXRCE-DDS client (its submodule is not fetched).
configure_board() {
  local f=$1
  sed -i -e 's/^CONFIG_MODULES_GYRO_FFT=y$/CONFIG_MODULES_GYRO_FFT=n/' \
         -e 's/^CONFIG_MODULES_UXRCE_DDS_CLIENT=y$/CONFIG_MODULES_UXRCE_DDS_CLIENT=n/' "$f"
  grep -qx 'CONFIG_MODULES_GYRO_FFT=n' "$f" && grep -qx 'CONFIG_MODULES_UXRCE_DDS_CLIENT=n' "$f" \
    || { log "board config change did not apply to $f"; exit 1; }
}

ensure_tools() {
  local missing=() t
  for t in cmake ninja g++ make; do command -v "$t" >/dev/null || missing+=("$t"); done
  if [[ ${#missing[@]} -gt 0 ]]; then
    log "installing from Debian: cmake ninja-build g++ make"
    apt-get update -qq && apt-get install -y -qq cmake ninja-build g++ make
  fi
}

ensure_venv() {
  if [[ ! -x $VENV/bin/python ]] || ! "$VENV/bin/python" -c "import em, jinja2, genmsg, kconfiglib" 2>/dev/null; then
    log "python build deps into $VENV"
    "${PYTHON:-python3.11}" -m venv "$VENV"
    "$VENV/bin/pip" install --quiet --disable-pip-version-check \
      "empy==3.3.4" "jinja2>=3" "pyros-genmsg" "kconfiglib" "jsonschema" "pyyaml" \
      "packaging" "future" "numpy" "lxml"
  fi
}

build() {
  export GIT_SUBMODULES_ARE_EVIL=1
  export PATH=$VENV/bin:$PATH
  mkdir -p "$BUILD"
  local t0=$SECONDS
  if [[ ! -f $BUILD/build.ninja ]]; then
    log "cmake configure"
    nice -n 10 cmake -S "$SRC" -B "$BUILD" -G Ninja -DCONFIG=px4_sitl_default \
      -DPYTHON_EXECUTABLE="$VENV/bin/python" >"$BUILD/../cmake.log" 2>&1 \
      || { tail -30 "$BUILD/../cmake.log" >&2; exit 1; }
  fi
  log "ninja -j$JOBS (nice 10), log in $HOME_DIR/build/ninja.log"
  nice -n 10 ninja -C "$BUILD" -j"$JOBS" >"$BUILD/../ninja.log" 2>&1 \
    || { tail -40 "$BUILD/../ninja.log" >&2; exit 1; }
  log "built $BUILD/bin/px4 in $((SECONDS - t0)) s"
}

mkdir -p "$HOME_DIR"
ensure_tools
if [[ $FORCE_SOURCE -eq 1 || ! -f $SRC/.git/HEAD ]] || [[ $(git -C "$SRC" describe --tags 2>/dev/null) != "$PX4_VERSION_TAG" ]]; then
  get_source
fi
[[ $SOURCE_ONLY -eq 0 ]] || { log "source ready: $SRC ($(git -C "$SRC" describe --tags))"; exit 0; }
ensure_venv
build
"$BUILD/bin/px4" -h >/dev/null 2>&1 || true
echo "$BUILD"
