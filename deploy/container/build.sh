#!/usr/bin/env bash
# Build facecodec's two container images with podman, from Debian packages only (no registry
# serves base images here):
#   1. localhost/facecodec-base:bookworm  an mmdebstrap root filesystem of Debian bookworm with
#      Python 3.11, venv and headless OpenGL (EGL, Mesa llvmpipe), imported with `podman import`;
#      made once, reused while it exists (--rebuild-base makes it again).
#   2. localhost/facecodec:VERSION        the service (Containerfile): the package and all of its
#      dependencies, as user facecodec.
#   3. localhost/facecodec-router:VERSION the pinned zenohd that `make zenohd` built
#      (Containerfile.router); skipped with a message when there is none (ZENOHD=path/to/zenohd).
# Usage, from anywhere:  deploy/container/build.sh [--rebuild-base | --base-only]
# Needs: podman, mmdebstrap (apt-get install -y podman mmdebstrap runc). Where podman's defaults
# cannot run (a sandbox with low rlimits, hybrid cgroups), set PODMAN_RUN_FLAGS, e.g.
#   PODMAN_RUN_FLAGS="--runtime runc --ulimit nofile=20000:20000 --ulimit nproc=1000:1000"
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
base=localhost/facecodec-base:bookworm
version="$(sed -n 's/^version = "\(.*\)"/\1/p' "$root/pyproject.toml" | head -1)"
flags=(${PODMAN_RUN_FLAGS:-})
for tool in podman mmdebstrap; do
  command -v "$tool" >/dev/null || { echo "build.sh: $tool is missing: apt-get install -y $tool" >&2; exit 1; }
done
if [ "${1:-}" = "--rebuild-base" ] || ! podman image exists "$base"; then
  tmp="$(mktemp -d)"
  trap 'rm -rf "$tmp"' EXIT
  echo "build.sh: making $base with mmdebstrap (about 1 min) ..." >&2
  mmdebstrap --quiet --variant=minbase \
    --include=python3,python3-venv,ca-certificates,passwd,libegl1,libegl-mesa0,libgl1,libgl1-mesa-dri \
    bookworm "$tmp/rootfs.tar"
  podman import --quiet "$tmp/rootfs.tar" "$base" >/dev/null
fi
[ "${1:-}" = "--base-only" ] && { echo "build.sh: $base" >&2; exit 0; }
# The host's pip cache (filled by `make test`) spares downloading every wheel again; the host's
# CA bundle (which may hold a proxy's CA) serves the build's downloads only: neither is kept in
# the image.
mkdir -p "${PIP_CACHE_DIR:-$HOME/.cache/pip}"
volumes=(-v "${PIP_CACHE_DIR:-$HOME/.cache/pip}:/root/.cache/pip")
[ -f /etc/ssl/certs/ca-certificates.crt ] && volumes+=(-v /etc/ssl/certs/ca-certificates.crt:/etc/ssl/certs/ca-certificates.crt:ro)
podman build --quiet "${flags[@]}" --network host "${volumes[@]}" \
  --build-arg BASE="$base" -f "$here/Containerfile" -t "localhost/facecodec:$version" "$root" >/dev/null
echo "build.sh: localhost/facecodec:$version" >&2
zenohd="${ZENOHD:-$("$root/.venv/bin/python" -c 'from transport.zenohd import find_zenohd; print(find_zenohd() or "")' 2>/dev/null || true)}"
if [ -z "$zenohd" ] || [ ! -x "$zenohd" ]; then
  echo "build.sh: no zenohd (make zenohd): the router image is not built" >&2
  exit 0
fi
context="$(mktemp -d)"
cp "$zenohd" "$context/zenohd"
cp "$here/Containerfile.router" "$context/"
podman build --quiet "${flags[@]}" --build-arg BASE="$base" -f "$context/Containerfile.router" \
  -t "localhost/facecodec-router:$version" "$context" >/dev/null
rm -rf "$context"
echo "build.sh: localhost/facecodec-router:$version ($zenohd)" >&2
