#!/usr/bin/env bash
# Everything a fresh Debian machine needs to build and test ehservo:
# system packages (apt), a virtual environment in .venv, the package built
# (as a wheel, build/wheel/) and the checkout installed into it, editable. Safe to rerun: it reinstalls only when a source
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
# lintian, systemd's systemd-analyze, strace for the unit's system-call filter).
APT_PACKAGES=(cmake ninja-build g++ make libeigen3-dev libtomlplusplus-dev doctest-dev clang libclang-rt-14-dev
              libbenchmark-dev valgrind rt-tests crossbuild-essential-arm64 qemu-user dpkg-dev lintian systemd strace)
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

# pip with its whole output in the log $1, showing only the build tool's own progress (ninja's [n/N] lines, as
# they come), and the log's end if it fails.
pip_logged() {
  local log=$1
  shift
  if ! .venv/bin/python -m pip -v --disable-pip-version-check "$@" 2>&1 | tee "$log" \
      | { grep --line-buffered -E '^ *\[[0-9]+/[0-9]+\] ' || true; } | sed -u 's/^ */setup:   /'; then
    echo "setup: pip $1 failed; the end of $log:" >&2
    tail -n 40 "$log" >&2
    exit 1
  fi
}

stamp=.venv/.ehservo-installed
if [ ! -f "$stamp" ] || [ -n "$(find CMakeLists.txt pyproject.toml apps cmake cpp bindings python firmware_config -newer "$stamp" -type f -print -quit)" ]; then
  mkdir -p build
  # Built without build isolation, from pyproject's own build requirements installed here: an isolated build
  # finds pybind11 in a new temporary directory each time, and so recompiles every object of build/<tag>/.
  # A setuptools that builds wheels itself (>= 70.1): the sdists among the dependencies (rtamt's
  # antlr4-python3-runtime) are built without isolation too, and the venv's own 65 has no bdist_wheel.
  # shellcheck disable=SC2046
  .venv/bin/python -m pip install -q --disable-pip-version-check "setuptools>=70.1" $(.venv/bin/python -c \
    'import tomllib; print(" ".join(tomllib.load(open("pyproject.toml", "rb"))["build-system"]["requires"]))')
  # The wheel, build/wheel/: what a user installs, and what the example suite's own venv holds
  # (scripts/acceptance.sh).
  echo "setup: building the ehservo wheel into build/wheel (the build's whole output: build/wheel.log)"
  rm -rf build/wheel
  pip_logged build/wheel.log wheel --no-build-isolation --no-deps --wheel-dir build/wheel .
  # .venv holds the checkout itself, editable: its python/ehservo and its firmware_config/ are what runs, so
  # an edited scenario takes effect at once; the C++ (_core, ehservo-rt) is rebuilt by running this again.
  echo "setup: installing the checkout into .venv, editable, with the test extras (build/editable.log)"
  pip_logged build/editable.log install --no-build-isolation -e ".[test]"
  touch "$stamp"
fi
