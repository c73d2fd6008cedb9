# The two commands of the README. Both set up a fresh machine first.
.PHONY: reproduce test test-cpp test-python setup

OUT ?= out

setup:
	bash scripts/setup.sh

# The main job: the paper's Cases 1-3 (tables, JSON, CSV, figures) and the
# studies beyond the paper, all in $(OUT)/.
reproduce: setup
	.venv/bin/ehservo reproduce --case all --out $(OUT)
	.venv/bin/ehservo study --out $(OUT)

# Every test: the C++ unit tests under ctest, then the Python suite.
test: setup test-cpp test-python

test-cpp:
	cmake -S . -B build/cpp -G Ninja -DCMAKE_BUILD_TYPE=Release -DEHSERVO_BUILD_TESTS=ON >/dev/null
	cmake --build build/cpp
	ctest --test-dir build/cpp --output-on-failure

test-python:
	.venv/bin/python -m pytest
