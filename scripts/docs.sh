#!/usr/bin/env bash
# make docs: the user documentation as a site, with MkDocs and mkdocstrings (the Python API from the
# docstrings, read statically: nothing of ehservo is built or imported), into build/docs/site.
# --strict: a warning (a broken link or anchor, a page left out of the nav, a docstring griffe cannot
# read) fails the build. Its own virtual environment, build/docs-venv, created once and reinstalled only
# when docs/requirements.txt changes.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=build/docs-venv
PYTHON=${PYTHON:-python3}
if [ ! -x "$VENV/bin/python" ]; then
  echo "docs: creating $VENV"
  mkdir -p build
  "$PYTHON" -m venv "$VENV"
fi

stamp=$VENV/.requirements-installed
if ! cmp -s docs/requirements.txt "$stamp"; then
  echo "docs: installing docs/requirements.txt into $VENV"
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check -r docs/requirements.txt
  cp docs/requirements.txt "$stamp"
fi

echo "docs: mkdocs build --strict (mkdocs.yml) into build/docs/site"
started=$(date +%s)
"$VENV/bin/python" -m mkdocs build --strict --clean --config-file mkdocs.yml --site-dir build/docs/site
echo "docs: built build/docs/site/index.html in $(( $(date +%s) - started )) s"
