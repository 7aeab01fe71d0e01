#!/usr/bin/env bash
# open3d needs Debian's libusb-1.0-0. Install it when running as root, else print the exact command and stop.
set -euo pipefail
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  exit 0
fi
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "Installing libusb-1.0-0 (needed by open3d)..."
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  exit 0
fi
echo "open3d needs the system library libusb-1.0-0, which is missing. Install it with:" >&2
echo "    sudo apt-get install -y libusb-1.0-0" >&2
exit 1
