#!/bin/sh
# Open3D's wheel links against libusb-1.0; install it when missing and we may (root with apt-get).
if ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then exit 0; fi
if [ "$(uname -s)" != "Linux" ]; then exit 0; fi
if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing libusb-1.0-0 (Open3D needs it)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null && exit 0
    echo "error: could not install libusb-1.0-0 with apt-get" >&2; exit 1
fi
echo "error: Open3D needs the system library libusb-1.0; install it (Debian/Ubuntu: sudo apt-get install libusb-1.0-0) and run make again" >&2
exit 1
