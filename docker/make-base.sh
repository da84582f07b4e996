#!/usr/bin/env bash
# A local stand-in for python:3.11-slim, made from Debian's packages, for machines that
# cannot pull from Docker Hub: debootstrap's minbase of bookworm + Debian's Python 3.11
# (3.11.2) with venv/ensurepip, imported as one layer. The Dockerfile only needs `python3`
# with `-m venv`, which both bases have.
#   sudo docker/make-base.sh [TAG]          (default snamd-base:bookworm-py3.11)
#   docker build --build-arg BASE=snamd-base:bookworm-py3.11 -t snamd .
# Cached: does nothing when TAG already exists (docker rmi TAG to remake it).
set -euo pipefail
TAG=${1:-snamd-base:bookworm-py3.11}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
DOCKER=${DOCKER:-docker}
if "$DOCKER" image inspect "$TAG" >/dev/null 2>&1; then
  echo "make-base: $TAG exists"; exit 0
fi
[ "$(id -u)" = 0 ] || { echo "make-base: debootstrap needs root" >&2; exit 1; }
command -v debootstrap >/dev/null || { echo "make-base: apt-get install debootstrap" >&2; exit 1; }
root=$(mktemp -d /tmp/snamd-base.XXXXXX)
trap 'rm -rf "$root"' EXIT
t0=$(date +%s)
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
  bookworm "$root" "$MIRROR" >"$root.log" 2>&1 \
  || { tail -20 "$root.log" >&2; rm -f "$root.log"; exit 1; }
rm -f "$root.log"
# The host's extra CAs (e.g. a TLS-intercepting proxy's) so pip in the build trusts what
# the host trusts; none on an ordinary machine.
if compgen -G "/usr/local/share/ca-certificates/*.crt" >/dev/null; then
  cp /usr/local/share/ca-certificates/*.crt "$root/usr/local/share/ca-certificates/"
  chroot "$root" update-ca-certificates >/dev/null 2>&1
fi
# Like python:3.11-slim: `python` exists, pip may install into the system Python (no
# PEP 668 marker), no docs, man pages, locales or apt lists, and (Debian's slim images'
# apt and dpkg settings) no apt caches or docs in the images built on it either.
cat >"$root/etc/apt/apt.conf.d/docker-clean" <<'CONF'
DPkg::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
APT::Update::Post-Invoke { "rm -f /var/cache/apt/archives/*.deb /var/cache/apt/archives/partial/*.deb /var/cache/apt/*.bin || true"; };
Dir::Cache::pkgcache "";
Dir::Cache::srcpkgcache "";
CONF
printf '%s\n' 'path-exclude /usr/share/doc/*' 'path-include /usr/share/doc/*/copyright' \
  'path-exclude /usr/share/man/*' 'path-exclude /usr/share/info/*' \
  'path-exclude /usr/share/locale/*' 'path-exclude /usr/share/lintian/*' \
  >"$root/etc/dpkg/dpkg.cfg.d/docker"
ln -sf python3 "$root/usr/bin/python"
rm -f "$root"/usr/lib/python3.*/EXTERNALLY-MANAGED
rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/*.bin "$root"/var/cache/apt/archives/*.deb \
  "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/info/* \
  "$root"/usr/share/locale/* "$root"/var/log/*.log
tar -C "$root" -c . | "$DOCKER" import \
  --change 'ENV LANG=C.UTF-8' \
  --change 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'CMD ["python3"]' \
  - "$TAG" >/dev/null
echo "make-base: $TAG made in $(( $(date +%s) - t0 )) s" \
  "($("$DOCKER" image inspect -f '{{.Size}}' "$TAG" | awk '{printf "%.0f MB", $1/1e6}'))"
