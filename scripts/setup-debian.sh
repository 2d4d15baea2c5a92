#!/bin/sh
# System libraries statbody needs on Debian/Ubuntu (run once per machine; uses sudo when not root):
#   libusb-1.0-0       open3d's wheel links it (ray casting for registration)
#   libgl1 libegl1 libx*  offscreen rendering (VTK/pyvista report figures) and Blender's bpy module
#   chromium           headless browser for the body viewer's test
set -eu
SUDO=""
[ "$(id -u)" = 0 ] || SUDO="sudo"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
$SUDO apt-get install -y -qq --no-install-recommends \
    libusb-1.0-0 libgl1 libegl1 libegl-mesa0 libglx-mesa0 libosmesa6 libxrender1 libxext6 libx11-6 libxfixes3 libxi6 \
    libxkbcommon0 libsm6 libice6 libxt6 chromium >/dev/null
