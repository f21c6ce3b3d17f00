#!/usr/bin/env bash
# Makes sure headless OpenGL can work: the OSMesa library (Debian/Ubuntu package libosmesa6) for
# PYOPENGL_PLATFORM=osmesa. Installs it with apt when it is missing and we are root; otherwise prints
# the exact command and fails.
set -euo pipefail
platform="${PYOPENGL_PLATFORM:-osmesa}"
if [ "$platform" != "osmesa" ]; then
  echo "ensure_gl: PYOPENGL_PLATFORM=$platform, not checking for OSMesa"
  exit 0
fi
if ldconfig -p 2>/dev/null | grep -q 'libOSMesa\.so'; then
  exit 0
fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
  echo "ensure_gl: libOSMesa missing, installing libosmesa6 with apt-get"
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libosmesa6 >/dev/null
  exit 0
fi
echo "ensure_gl: the OSMesa library (libOSMesa.so) is missing. Install it with:" >&2
echo "    sudo apt-get install -y libosmesa6" >&2
echo "or use a GPU with PYOPENGL_PLATFORM=egl." >&2
exit 1
