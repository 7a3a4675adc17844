#!/usr/bin/env bash
# Installs what the test suite needs on Debian 12 (bookworm), as root:
#   - Mesa 25 lavapipe from bookworm-backports (Vulkan 1.4 with ray queries and ray-tracing
#     pipelines; bookworm's own Mesa 22 has neither), the Vulkan loader, spirv-tools
#   - the Khronos validation layer (bookworm's vulkan-validationlayers; CI runs some GPU tests
#     with SHELLMARCH_VALIDATION=1, where its errors fail them)
#   - Open MPI 4.1 and libclang (bindgen for the `mpi` crate), pkg-config
#   - gfortran (the in-situ crate's Fortran module test)
#   - Xvfb and xauth (`xvfb-run`: the viewer's test in a real X11 window) and the X11 libraries
#     winit loads at run time (libX11, libXcursor, libXi, libXrandr, libxkbcommon-x11)
# Other systems: install a Vulkan loader + a Vulkan driver (Mesa >= 24 lavapipe works),
# Open MPI or MPICH development files, libclang and pkg-config.
set -euo pipefail
SUDO=""
if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
# Seen on a dev VM: /dev/null deleted and then re-created as a regular file by a redirection;
# apt-key (as _apt) then cannot write it and cargo's rustc probe reads apt's output as source.
if [ ! -c /dev/null ]; then
  echo "install-deps: /dev/null is not a character device; re-creating it" >&2
  $SUDO rm -f /dev/null && $SUDO mknod -m 666 /dev/null c 1 3
fi
if ! grep -rqs bookworm-backports /etc/apt/sources.list /etc/apt/sources.list.d/; then
  uri=$(awk '/^URIs:/{print $2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || true)
  uri=${uri:-http://deb.debian.org/debian}
  printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' "$uri" \
    | $SUDO tee /etc/apt/sources.list.d/bookworm-backports.sources >/dev/null
fi
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends \
  libvulkan1 vulkan-tools vulkan-validationlayers spirv-tools libclang-dev clang libopenmpi-dev openmpi-bin pkg-config gfortran \
  xvfb xauth libx11-6 libx11-xcb1 libxcursor1 libxi6 libxrandr2 libxkbcommon-x11-0 >/dev/null
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends \
  -t bookworm-backports mesa-vulkan-drivers >/dev/null
echo "installed: $(dpkg-query -W -f='${Package} ${Version}\n' mesa-vulkan-drivers vulkan-validationlayers libopenmpi-dev libclang-dev | tr '\n' ';')"
