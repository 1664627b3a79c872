#!/usr/bin/env bash
# Headless Chromium for the decoder's live-view test (Debian's package `chromium`, about 20 s).
# Installs it when missing and this user may use apt-get; otherwise says what to run and exits 1.
set -u
if command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1; then
  exit 0
fi
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "facecodec: installing Debian's chromium for the live-view test ..." >&2
  if apt-get install -y -q chromium >/dev/null 2>&1 || { apt-get update -q >/dev/null 2>&1 && apt-get install -y -q chromium >/dev/null 2>&1; }; then
    exit 0
  fi
fi
echo "facecodec: headless Chromium is missing: run 'apt-get install -y chromium' (the live-view test is skipped without it)" >&2
exit 1
