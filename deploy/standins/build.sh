#!/usr/bin/env bash
# The base images docker-compose.yml names, built locally when they cannot be pulled.
#
#   deploy/standins/build.sh          # pull python:3.11-slim and eclipse/zenoh:1.10.2, or build stand-ins
#
# For each image: if it is present already, or `docker pull` gets it, nothing is built. Otherwise:
#   python:3.11-slim   a Debian bookworm root filesystem (debootstrap --variant=minbase) with
#                      python3 (3.11), python3-pip, python3-venv and ca-certificates, imported
#                      with `docker import`; `python` and `pip` on PATH, no EXTERNALLY-MANAGED
#                      marker (pip installs system-wide, as in the real image), and this host's
#                      pip configuration and CA bundle copied in, so that pip inside
#                      `docker build` reaches the package index as this host does.
#   eclipse/zenoh:1.10.2  that image plus the eclipse-zenoh Python package of the same version;
#                      its /zenohd runs a Python Zenoh session from the `-c` json5 file (mode
#                      "router" there) until SIGTERM (deploy/standins/zenohd.py).
# Each line of output says which it did. The root filesystem is cached in
# $SKYTOW_STANDIN_CACHE (default /var/cache/skytow-standins), so a second build is quick.
# Needs root (debootstrap) and Debian's debootstrap package for the stand-ins.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
python_image=python:3.11-slim
zenoh_image=eclipse/zenoh:1.10.2
zenoh_version=1.10.2
cache="${SKYTOW_STANDIN_CACHE:-/var/cache/skytow-standins}"
pull_timeout="${SKYTOW_PULL_TIMEOUT_S:-60}"

have() { docker image inspect "$1" >/dev/null 2>&1; }

pulled() {
  if have "$1"; then
    echo "standins: $1 is present (label skytow.standin=$(docker image inspect -f '{{index .Config.Labels "skytow.standin"}}' "$1" 2>/dev/null || true))"
    return 0
  fi
  if timeout "$pull_timeout" docker pull -q "$1" >/dev/null 2>&1; then
    echo "standins: pulled $1 (the real image)"
    return 0
  fi
  return 1
}

build_python() {
  local tarball="$cache/bookworm-python3-minbase.tar"
  if [ ! -s "$tarball" ]; then
    command -v debootstrap >/dev/null || { echo "standins: debootstrap is missing (apt-get install debootstrap)" >&2; exit 1; }
    local root
    root="$(mktemp -d /var/tmp/skytow-rootfs.XXXXXX)"
    trap 'rm -rf "$root"' RETURN
    echo "standins: debootstrap --variant=minbase bookworm (python3, pip, venv, ca-certificates) ..."
    debootstrap --variant=minbase --include=python3,python3-pip,python3-venv,ca-certificates \
      bookworm "$root" http://deb.debian.org/debian >"$cache/debootstrap.log" 2>&1 \
      || { echo "standins: debootstrap failed; see $cache/debootstrap.log" >&2; tail -5 "$cache/debootstrap.log" >&2; exit 1; }
    ln -sf /usr/bin/python3 "$root/usr/local/bin/python"
    ln -sf /usr/bin/pip3 "$root/usr/local/bin/pip"
    rm -f "$root"/usr/lib/python3*/EXTERNALLY-MANAGED
    # What the real slim image does not carry either: apt lists, caches, docs.
    rm -rf "$root"/var/lib/apt/lists/* "$root"/var/cache/apt/*.bin "$root"/usr/share/doc/* "$root"/usr/share/man/*
    tar -C "$root" -cf "$tarball.part" . && mv "$tarball.part" "$tarball"
  fi
  local context
  context="$(mktemp -d)"
  trap 'rm -rf "$context"' RETURN
  # The host's pip configuration and CA bundle, so pip in `docker build` goes where the host's goes.
  cp /etc/ssl/certs/ca-certificates.crt "$context/ca-certificates.crt"
  { echo "[global]"; echo "cert = /etc/ssl/certs/ca-certificates.crt"
    pip config list 2>/dev/null | grep -E "^global\.(index-url|timeout|trusted-host)=" \
      | sed -E "s/^global\.([^=]*)='?([^']*)'?$/\1 = \2/" || true; } >"$context/pip.conf"
  docker import -c 'ENV PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin LANG=C.UTF-8' \
    -c 'LABEL skytow.standin=debootstrap-bookworm' -c 'CMD ["python3"]' "$tarball" skytow-standin/rootfs:bookworm >/dev/null
  cat >"$context/Dockerfile" <<'EOF'
FROM skytow-standin/rootfs:bookworm
COPY ca-certificates.crt /etc/ssl/certs/ca-certificates.crt
COPY pip.conf /etc/pip.conf
LABEL skytow.standin=debootstrap-bookworm
EOF
  docker build -q -t "$python_image" "$context" >/dev/null
  echo "standins: built $python_image as a stand-in (debootstrap bookworm, $(docker run --rm "$python_image" python --version))"
}

build_zenoh() {
  docker build -q --build-arg "ZENOH_VERSION=$zenoh_version" -t "$zenoh_image" -f "$here/zenoh.Dockerfile" "$here" >/dev/null
  echo "standins: built $zenoh_image as a stand-in (a Python Zenoh $zenoh_version session in router mode as /zenohd)"
}

mkdir -p "$cache"
pulled "$python_image" || build_python
pulled "$zenoh_image" || build_zenoh
