#!/usr/bin/env bash
# The example suite of a user's own (examples/acceptance/) run the way a third party runs it: a virtual
# environment of its own (build/acceptance/venv) with the wheel scripts/setup.sh built (build/wheel/)
# installed from it, the suite copied out of this checkout (build/acceptance/suite), pytest started there.
# Nothing of this repository's tests, conftest or source tree is on its path: what passes is the plugin as
# installed. The vcan test is required to run (--ehservo-require-vcan): make test prepares the VM first.
set -euo pipefail
cd "$(dirname "$0")/.."

wheel=$(ls build/wheel/ehservo-*.whl 2>/dev/null || true)
[ -n "$wheel" ] || { echo "acceptance: no wheel in build/wheel: run scripts/setup.sh first" >&2; exit 2; }

root=build/acceptance
PYTHON=${PYTHON:-python3}
if [ ! -x "$root/venv/bin/python" ]; then
  echo "acceptance: creating $root/venv"
  mkdir -p "$root"
  "$PYTHON" -m venv "$root/venv"
fi
echo "acceptance: installing $(basename "$wheel") into $root/venv"
"$root/venv/bin/python" -m pip install -q --disable-pip-version-check --force-reinstall --no-deps "$wheel"
# what a user's suite needs: ehservo and pytest (the [test] extra is this repository's own test tools)
"$root/venv/bin/python" -m pip install -q --disable-pip-version-check "$wheel" pytest

rm -rf "$root/suite" "$root/artifacts"
cp -r examples/acceptance "$root/suite"
cd "$root/suite"
echo "acceptance: pytest in $root/suite"
../venv/bin/python -m pytest --ehservo-require-vcan --ehservo-artifacts ../artifacts --junitxml ../junit.xml
