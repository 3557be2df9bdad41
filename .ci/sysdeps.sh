#!/usr/bin/env bash
# Install a system library the project needs when it is missing: as root through apt-get,
# otherwise stop with a one-line message that names it.
set -euo pipefail
what=${1:?usage: sysdeps.sh libusb|chromium}
case "$what" in
  libusb)   pkg=libusb-1.0-0; present() { ldconfig -p 2>/dev/null | grep 'libusb-1.0.so.0' >/dev/null; } ;;
  chromium) pkg=chromium;     present() { command -v chromium >/dev/null 2>&1; } ;;
  *) echo "error: unknown system dependency '$what'" >&2; exit 2 ;;
esac
present && exit 0
if [ "$(id -u)" -ne 0 ] || ! command -v apt-get >/dev/null 2>&1; then
  echo "error: missing system package '$pkg' (needed for $what); install it, e.g. 'sudo apt-get install -y $pkg'" >&2
  exit 1
fi
echo "installing system package $pkg ..." >&2
export DEBIAN_FRONTEND=noninteractive
apt-get update -qq >/dev/null
apt-get install -y -qq --no-install-recommends "$pkg" >/dev/null
present || { echo "error: installed $pkg but $what is still not found" >&2; exit 1; }
