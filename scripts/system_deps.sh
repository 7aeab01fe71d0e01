#!/usr/bin/env bash
# open3d needs Debian's libusb-1.0-0. Without --install: exit 0 when it is there, else print the command and exit 1.
# With --install (make system-deps): install it with apt-get (as root) when it is missing.
set -euo pipefail
# the library list is read whole first: `ldconfig -p | grep -q` under pipefail fails at random (grep -q exits at
# the first match, ldconfig then dies of SIGPIPE and the pipeline reports that)
libraries=$(ldconfig -p 2>/dev/null || true)
if grep -q 'libusb-1.0.so.0' <<<"$libraries"; then
  exit 0
fi
if [ "${1:-}" = "--install" ]; then
  if [ "$(id -u)" -ne 0 ]; then
    echo "make system-deps needs root: sudo make system-deps (or sudo apt-get install -y libusb-1.0-0)" >&2
    exit 1
  fi
  echo "Installing libusb-1.0-0 (needed by open3d)..."
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  exit 0
fi
echo "open3d needs the system library libusb-1.0-0, which is missing. Install it with:" >&2
echo "    make system-deps        (or: sudo apt-get install -y libusb-1.0-0)" >&2
exit 1
