#!/usr/bin/env bash
# snamd's install on the drone (docs/raspberry-pi.md, section 3), for Raspberry Pi OS
# Bookworm 64-bit and plain Debian bookworm arm64. tests/test_arm64.py runs this very file in
# an emulated Debian arm64 root filesystem, so the doc and the test cannot drift apart.
#
#   sudo docs/pi-install.sh                      # online: Debian's apt, then PyPI
#   sudo docs/pi-install.sh --wheelhouse DIR     # offline: Python wheels from DIR only
#   docs/pi-install.sh --fetch-wheels DIR        # on any connected machine: fill DIR
#
# Run it from the checkout it installs (/opt/snamd/src in the doc). It is idempotent: run it
# again after `git pull` to update; an existing /etc/snamd/snamd.yaml is kept.
set -euo pipefail
SRC=$(cd "$(dirname "$0")/.." && pwd)
VENV=/opt/snamd/venv
# python3-venv: Debian splits venv/ensurepip out of python3. i2c-tools: i2cdetect, and on plain
# Debian the i2c group plus the udev rule that gives it /dev/i2c-* (Raspberry Pi OS has both).
APT_PACKAGES=(python3-venv i2c-tools)

mode=online wheels=
case "${1:-}" in
  "") ;;
  --wheelhouse) mode=offline wheels=$(realpath "${2:?--wheelhouse DIR}") ;;
  --fetch-wheels) mode=fetch wheels=${2:?--fetch-wheels DIR} ;;
  *) echo "usage: $0 [--wheelhouse DIR | --fetch-wheels DIR]" >&2; exit 2 ;;
esac

if [ "$mode" = fetch ]; then
  # pip on any OS or CPU resolves the lock for the drone's: CPython 3.11 (bookworm's), aarch64,
  # glibc 2.36. pip 23 does not expand a manylinux_2_36 tag downwards, so the glibc levels
  # the wheels use are listed. setuptools and wheel are the build backend of snamd itself.
  platforms=()
  for p in manylinux_2_28 manylinux_2_27 manylinux_2_26 manylinux_2_24 manylinux2014; do
    platforms+=(--platform "${p}_aarch64")
  done
  ${PIP:-python3 -m pip} download --dest "$wheels" --only-binary=:all: \
    --python-version 3.11 --implementation cp --abi cp311 "${platforms[@]}" \
    -c "$SRC/constraints.txt" "$SRC" "setuptools>=68" wheel
  echo "pi-install: wheels for the drone in $wheels; copy them and this checkout over," \
    "then: sudo docs/pi-install.sh --wheelhouse DIR"
  exit 0
fi

[ "$(id -u)" = 0 ] || { echo "pi-install: run as root (sudo $0 $*)" >&2; exit 1; }

missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "pi-install: apt-get install ${missing[*]}"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}"
fi

# The service account: sysusers.d creates the i2c group where the OS has none, which
# `useradd --groups i2c` would refuse on plain Debian without i2c-tools.
install -D -m 0644 "$SRC/systemd/snamd.sysusers" /etc/sysusers.d/snamd.conf
systemd-sysusers /etc/sysusers.d/snamd.conf

[ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
# The lock pins every package the drone gets. pip builds snamd in an isolated environment
# with setuptools >= 68 (bookworm ships 66.1.1), fetched from PyPI or taken from the wheelhouse.
pip_args=(-c "$SRC/constraints.txt")
[ "$mode" = offline ] && pip_args+=(--no-index --find-links "$wheels")
"$VENV/bin/pip" install -q --disable-pip-version-check "${pip_args[@]}" "$SRC"

[ -e /etc/snamd/snamd.yaml ] || install -D -m 0644 "$SRC/configs/drone.yaml" /etc/snamd/snamd.yaml
"$VENV/bin/snamd" --help >/dev/null
echo "pi-install: $("$VENV/bin/pip" list --disable-pip-version-check 2>/dev/null \
  | awk '$1 == "snamd" || $1 == "mavsdk" {printf "%s %s  ", $1, $2}')in $VENV"
