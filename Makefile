# The two commands of the README. Both set up a fresh machine first.
.PHONY: reproduce test test-cpp test-fuzz test-python vm-prepare bench setup

OUT ?= out

setup:
	bash scripts/setup.sh

# The main job: the paper's Cases 1-3 (tables, JSON, CSV, figures) and the
# studies beyond the paper, all in $(OUT)/.
reproduce: setup
	.venv/bin/ehservo reproduce --case all --out $(OUT)
	.venv/bin/ehservo study --out $(OUT)

# Every test: the C++ unit tests under ctest, the bounded fuzz run, then the Python suite.
test: setup vm-prepare test-cpp test-fuzz test-python

# The CAN tests run in a QEMU VM with Debian's kernel (this kernel has no CAN):
# qemu, the kernel and the initramfs, fetched and built once into ~/.cache.
vm-prepare:
	python3 tools/vcan_vm.py --prepare

test-cpp:
	cmake -S . -B build/cpp -G Ninja -DCMAKE_BUILD_TYPE=Release -DEHSERVO_BUILD_TESTS=ON >/dev/null
	cmake --build build/cpp
	ctest --test-dir build/cpp --output-on-failure

# libFuzzer on the controller node's frame handling, bounded and seeded: the
# corpus in cpp/fuzz/corpus is the seed, new inputs go to build/fuzz/corpus.
test-fuzz:
	CC=clang CXX=clang++ cmake -S . -B build/fuzz -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo \
	  -DEHSERVO_BUILD_TESTS=OFF -DEHSERVO_BUILD_RT=OFF -DEHSERVO_BUILD_FUZZ=ON >/dev/null
	cmake --build build/fuzz
	rm -rf build/fuzz/corpus && mkdir -p build/fuzz/corpus
	build/fuzz/fuzz_controller_node -runs=200000 -seed=1 -print_final_stats=1 build/fuzz/corpus cpp/fuzz/corpus \
	  > build/fuzz/fuzz.log 2>&1 || { tail -60 build/fuzz/fuzz.log; exit 1; }
	tail -7 build/fuzz/fuzz.log

# The benchmarks: bench/results.json and bench/results.md (about 5 minutes).
bench: setup
	.venv/bin/python bench/run_bench.py

test-python:
	.venv/bin/python -m pytest
