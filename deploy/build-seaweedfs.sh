#!/usr/bin/env bash
# Build SeaweedFS's `weed` at one pinned version into ROOT/bin (make seaweedfs), from the Go
# module proxy: its go.mod has replace directives, so `go install module@version` refuses it;
# the module's source is built as the main module instead, in a temporary copy.
# Usage: deploy/build-seaweedfs.sh VERSION ROOT
set -euo pipefail
version="$1"
root="$(mkdir -p "$2" && cd "$2" && pwd)"
command -v go >/dev/null || { echo "make seaweedfs needs Go 1.26 (https://go.dev/dl/)" >&2; exit 1; }
work="$(mktemp -d)"
trap 'chmod -R u+w "$work" 2>/dev/null; rm -rf "$work"' EXIT
info="$(cd "$work" && go mod download -json "github.com/seaweedfs/seaweedfs@$version")"
source_dir="$(printf '%s' "$info" | sed -n 's/^[[:space:]]*"Dir": "\(.*\)",$/\1/p')"
[ -d "$source_dir" ] || { echo "go mod download gave no source folder: $info" >&2; exit 1; }
cp -r "$source_dir" "$work/src"
chmod -R u+w "$work/src"
(cd "$work/src" && CGO_ENABLED=0 go build -trimpath -o "$root/bin/weed.partial" ./weed)
mv "$root/bin/weed.partial" "$root/bin/weed"
echo "$version" > "$root/VERSION"
