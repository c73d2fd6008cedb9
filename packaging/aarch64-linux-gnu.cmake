# Cross build for arm64 control PCs with Debian's cross toolchain
# (crossbuild-essential-arm64):
#   cmake -S . -B build/arm64 --toolchain packaging/aarch64-linux-gnu.cmake
# Eigen, toml++ and doctest are header-only: the build machine's copies serve
# any target. Eigen's own folder (/usr/include/eigen3) is used as it is;
# toml++ and doctest sit in /usr/include itself, so CMakeLists.txt links
# their folders into the build tree: the cross compiler never sees the build
# machine's /usr/include. Tests run under
# Debian's qemu-user (qemu-aarch64) against the cross toolchain's libraries.
set(CMAKE_SYSTEM_NAME Linux)
set(CMAKE_SYSTEM_PROCESSOR aarch64)
set(CMAKE_C_COMPILER aarch64-linux-gnu-gcc)
set(CMAKE_CXX_COMPILER aarch64-linux-gnu-g++)

set(CMAKE_FIND_ROOT_PATH /usr/aarch64-linux-gnu)
set(CMAKE_FIND_ROOT_PATH_MODE_PROGRAM NEVER)
set(CMAKE_FIND_ROOT_PATH_MODE_LIBRARY ONLY)
set(CMAKE_FIND_ROOT_PATH_MODE_INCLUDE BOTH)
set(CMAKE_FIND_ROOT_PATH_MODE_PACKAGE BOTH)

set(CMAKE_CROSSCOMPILING_EMULATOR qemu-aarch64 -L /usr/aarch64-linux-gnu)
