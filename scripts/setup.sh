#!/usr/bin/env bash
# Everything a fresh Debian machine needs to build and test ehservo:
# system packages (apt), a virtual environment in .venv, the package built
# and installed into it. Safe to rerun: it reinstalls only when a source
# file is newer than the last install.
#
#   scripts/setup.sh                the system packages, then .venv
#   scripts/setup.sh --system-only  the system packages alone (make deb)
set -euo pipefail
cd "$(dirname "$0")/.."

# The one list of system packages: the build (cmake, ninja, g++, Eigen, toml++,
# doctest), the fuzzer (clang and its runtime), the benchmarks (Google
# Benchmark, valgrind, rt-tests' cyclictest), the Debian packages and their
# checks (the arm64 cross toolchain, qemu-user for its tests, dpkg-dev,
# lintian, systemd's systemd-analyze).
APT_PACKAGES=(cmake ninja-build g++ make libeigen3-dev libtomlplusplus-dev doctest-dev clang libclang-rt-14-dev
              libbenchmark-dev valgrind rt-tests crossbuild-essential-arm64 qemu-user dpkg-dev lintian systemd)
missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup: installing ${missing[*]}"
  sudo_cmd=()
  [ "$(id -u)" -ne 0 ] && sudo_cmd=(sudo)
  "${sudo_cmd[@]}" apt-get update -qq
  DEBIAN_FRONTEND=noninteractive "${sudo_cmd[@]}" apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

[ "${1:-}" = "--system-only" ] && exit 0

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  "$PYTHON" -m venv .venv
fi

stamp=.venv/.ehservo-installed
if [ ! -f "$stamp" ] || [ -n "$(find CMakeLists.txt pyproject.toml apps cmake cpp bindings python firmware_config -newer "$stamp" -type f -print -quit)" ]; then
  echo "setup: building and installing ehservo into .venv"
  .venv/bin/python -m pip install -q --disable-pip-version-check ".[test]"
  touch "$stamp"
fi
