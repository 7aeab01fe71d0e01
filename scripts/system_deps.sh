#!/usr/bin/env bash
# open3d needs Debian's libusb-1.0-0. When it is there: nothing, exit 0. When it is missing: installed with apt-get
# (saying so) where this runs as root and apt-get exists; else the command is printed and the exit status is 1.
# --install (make system-deps) insists: missing and not root is an error that says to use sudo.
set -euo pipefail
# the library list is read whole first: `ldconfig -p | grep -q` under pipefail fails at random (grep -q exits at
# the first match, ldconfig then dies of SIGPIPE and the pipeline reports that)
libraries=$(ldconfig -p 2>/dev/null || true)
if grep -q 'libusb-1.0.so.0' <<<"$libraries"; then
  exit 0
fi
if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "open3d needs the system library libusb-1.0-0, which is missing: installing it (apt-get install libusb-1.0-0)..."
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  echo "libusb-1.0-0 installed."
  exit 0
fi
if [ "${1:-}" = "--install" ] && [ "$(id -u)" -ne 0 ]; then
  echo "make system-deps needs root: sudo make system-deps (or sudo apt-get install -y libusb-1.0-0)" >&2
  exit 1
fi
echo "open3d needs the system library libusb-1.0-0, which is missing. Install it with:" >&2
echo "    sudo make system-deps        (or: sudo apt-get install -y libusb-1.0-0)" >&2
exit 1
