#!/usr/bin/env bash
# Check the system libraries facecodec needs before creating the virtual environment.
# Prints one line naming the Debian package(s) to install, and fails, when something is missing.
set -u
missing=()
have_lib() { ldconfig -p 2>/dev/null | grep -q "$1" || ls /usr/lib/*-linux-gnu/"$1"* >/dev/null 2>&1; }
have_lib "libEGL.so.1" || missing+=("libegl1")
have_lib "libEGL_mesa.so.0" || missing+=("libegl-mesa0")
compgen -G "/usr/lib/*-linux-gnu/dri/swrast_dri.so" >/dev/null || compgen -G "/usr/lib/*-linux-gnu/libgallium*.so" >/dev/null || missing+=("libgl1-mesa-dri")
have_lib "libGL.so.1" || missing+=("libgl1")
if [ ${#missing[@]} -gt 0 ]; then
  echo "facecodec: headless OpenGL (EGL/Mesa) is missing: run 'apt-get install -y ${missing[*]}' (Debian packages ${missing[*]})" >&2
  exit 1
fi
if ! "${PYTHON:-python3}" -c "import venv, ensurepip" >/dev/null 2>&1; then
  echo "facecodec: Python's venv module is missing: run 'apt-get install -y python3-venv' (Debian package python3-venv)" >&2
  exit 1
fi
