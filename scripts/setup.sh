#!/usr/bin/env bash
# Everything a fresh Debian machine needs to build and test ehservo:
# system packages (apt), a virtual environment in .venv, the package built
# and installed into it. Safe to rerun: it reinstalls only when a source
# file is newer than the last install.
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PACKAGES=(cmake ninja-build g++ make libeigen3-dev libtomlplusplus-dev doctest-dev clang libclang-rt-14-dev libbenchmark-dev valgrind rt-tests)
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

PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv"
  "$PYTHON" -m venv .venv
fi

stamp=.venv/.ehservo-installed
if [ ! -f "$stamp" ] || [ -n "$(find CMakeLists.txt pyproject.toml cpp bindings python firmware_config -newer "$stamp" -type f -print -quit)" ]; then
  echo "setup: building and installing ehservo into .venv"
  .venv/bin/python -m pip install -q --disable-pip-version-check ".[test]"
  touch "$stamp"
fi
