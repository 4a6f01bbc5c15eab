#!/usr/bin/env bash
# System libraries the nerfstudio stack needs but pip cannot provide: libusb-1.0 for open3d (nerfstudio's PLY loader).
# As root: apt-get install. Otherwise: unpack the .deb into SYSROOT (the Makefile puts it on LD_LIBRARY_PATH).
set -euo pipefail
sysroot=${1:?usage: install_system_deps.sh SYSROOT}
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then exit 0; fi
if [ -e "$sysroot/usr/lib/x86_64-linux-gnu/libusb-1.0.so.0" ]; then exit 0; fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
else
    tmp=$(mktemp -d)
    (cd "$tmp" && apt-get download libusb-1.0-0 >/dev/null)
    mkdir -p "$sysroot" && dpkg -x "$tmp"/libusb-1.0-0_*.deb "$sysroot"
    rm -rf "$tmp"
fi
