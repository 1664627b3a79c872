#!/usr/bin/env bash
# System packages some tests need, from Debian: `chromium` (the decoder's live view opened in a
# real headless browser, ~20 s to install) and `postgresql` (the service on a real PostgreSQL; the
# tests start a throwaway cluster themselves) and `nginx` (deploy/nginx/ in front of the service,
# tests/service/test_reverse_proxy.py) and the container tools. Installs what is missing when this user may use
# apt-get; otherwise says what to run and exits 1 (those tests then skip with a message).
set -u
missing=()
command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || missing+=("chromium")
compgen -G "/usr/lib/postgresql/*/bin/initdb" >/dev/null || missing+=("postgresql")
command -v nginx >/dev/null 2>&1 || [ -x /usr/sbin/nginx ] || missing+=("nginx")
# The container images (tests/test_container.py): podman, runc (crun refuses hybrid cgroups),
# mmdebstrap for the base root filesystem, podman-compose for compose.yaml.
for tool in podman runc mmdebstrap podman-compose; do
  command -v "$tool" >/dev/null 2>&1 || missing+=("$tool")
done
[ ${#missing[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "facecodec: installing Debian's ${missing[*]} for the tests ..." >&2
  if apt-get install -y -q "${missing[@]}" >/dev/null 2>&1 || { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q "${missing[@]}" >/dev/null 2>&1; }; then
    exit 0
  fi
fi
echo "facecodec: missing ${missing[*]}: run 'apt-get install -y ${missing[*]}' (the tests that need them are skipped)" >&2
exit 1
