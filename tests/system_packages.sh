#!/bin/sh
# The system packages the tests need (Debian names), checked before every test run: installed when we
# are root (CI, a fresh machine), otherwise named in one line. Qt offscreen needs the shared libraries and
# real fonts (missing fonts turn text into boxes); the frozen-bundle test needs objdump (binutils); the 3-D
# map's test renders OpenGL on a virtual X display (Xvfb, Qt's xcb platform libraries, Mesa); the tests of
# the compiled rod iteration and camera renderer need the install to have built them (gcc, the C library's
# headers), so this runs before the venv is set up.
packages="gcc libc6-dev libegl1 libgl1 libfontconfig1 libfreetype6 libxkbcommon0 libglib2.0-0 libdbus-1-3 fontconfig
  fonts-dejavu-core binutils iproute2 xvfb xauth libgl1-mesa-dri libxcb-cursor0 libxkbcommon-x11-0 libxcb-icccm4
  libxcb-image0 libxcb-keysyms1 libxcb-randr0 libxcb-render-util0 libxcb-shape0 libxcb-xfixes0 libxcb-xkb1"

if ! command -v dpkg >/dev/null 2>&1; then
    echo "note: not a Debian system; the tests need the equivalents of: $(echo $packages)"
    exit 0
fi
missing=""
for pkg in $packages; do
    dpkg -s "$pkg" >/dev/null 2>&1 || missing="$missing $pkg"
done
[ -z "$missing" ] && exit 0
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "installing the system packages the tests need:$missing"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $missing >/dev/null
    exit $?
fi
echo "the tests need these system packages first: sudo apt-get install$missing" >&2
exit 2
