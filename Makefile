# The two commands of the README. Both set up a fresh machine first.
.PHONY: reproduce test test-cpp test-cpp-arm64 test-fuzz fuzz-long test-python test-acceptance vm-prepare bench bench-soak setup setup-system deb docs

OUT ?= out

# The targets run one after another, whatever -j says: test-cpp and the packages' test share build/cpp, and the
# VM's tests must run alone. The builds inside are parallel (ninja, ctest -j, pytest-xdist).
.NOTPARALLEL:

setup:
	bash scripts/setup.sh

# The system packages alone (apt), for targets that need no virtual environment.
setup-system:
	bash scripts/setup.sh --system-only

# The main job: the paper's Cases 1-3 (tables, JSON, CSV, figures) and the
# studies beyond the paper, all in $(OUT)/.
reproduce: setup
	.venv/bin/ehservo reproduce --case all --out $(OUT)
	.venv/bin/ehservo study --out $(OUT)

# Every test: the docs site, the C++ unit tests under ctest (natively and,
# cross-built, for arm64 under qemu-aarch64), the bounded fuzz run, the Python
# suite (which builds and checks the Debian packages too), then the example
# suite of a user's own from a venv of its own with the built wheel.
test: setup docs vm-prepare test-cpp test-cpp-arm64 test-fuzz test-python test-acceptance

# The CAN tests run in a QEMU VM with Debian's kernel (this kernel has no CAN):
# qemu, the kernel and the initramfs, fetched and built once into ~/.cache.
vm-prepare:
	.venv/bin/python -m ehservo.vcan_vm --prepare

# One build tree per architecture, build/cpp and build/arm64, for the C++ tests and the Debian packages alike:
# the packages built after the tests (tests/test_packages.py) compile nothing again. cpack installs what was
# built (CMAKE_SKIP_INSTALL_ALL_DEPENDENCY), so `make deb` alone builds ehservo-rt, not the tests.
CMAKE_TREE = -G Ninja -DCMAKE_BUILD_TYPE=Release -DEHSERVO_BUILD_TESTS=ON -DCMAKE_SKIP_INSTALL_ALL_DEPENDENCY=ON
ARM64 = --toolchain packaging/aarch64-linux-gnu.cmake

test-cpp:
	cmake -S . -B build/cpp $(CMAKE_TREE) >/dev/null
	cmake --build build/cpp
	ctest --test-dir build/cpp --output-on-failure -j 2

# The same unit tests built for arm64 with Debian's cross toolchain, run by
# ctest through qemu-aarch64 (CMAKE_CROSSCOMPILING_EMULATOR): a
# wrong-architecture assumption fails here.
test-cpp-arm64:
	cmake -S . -B build/arm64 $(CMAKE_TREE) $(ARM64) >/dev/null
	cmake --build build/arm64
	ctest --test-dir build/arm64 --output-on-failure -j 2

# The Debian packages of ehservo-rt, amd64 (native) and arm64 (cross-built),
# into build/deb/, each checked by lintian (no errors). Install with dpkg -i.
deb: setup-system
	@[ "$$(dpkg --print-architecture)" = amd64 ] || { echo "make deb: builds on an amd64 machine (arm64 by cross-compiling)"; exit 2; }
	cmake -S . -B build/cpp $(CMAKE_TREE) >/dev/null
	cmake -S . -B build/arm64 $(CMAKE_TREE) $(ARM64) >/dev/null
	rm -rf build/deb && mkdir -p build/deb
	for tree in cpp arm64; do \
	  cmake --build build/$$tree --target ehservo-rt ehservo_package_docs || exit 1; \
	  (cd build/$$tree && cpack -G DEB -B $(CURDIR)/build/deb >/dev/null) || exit 1; \
	done
	rm -rf build/deb/_CPack_Packages
	lintian --fail-on error build/deb/*.deb
	@ls build/deb/*.deb

# libFuzzer on the controller node's frame handling, bounded and seeded: the
# corpus in cpp/fuzz/corpus is the seed, new inputs go to build/fuzz/corpus.
test-fuzz:
	CC=clang CXX=clang++ cmake -S . -B build/fuzz -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo \
	  -DEHSERVO_BUILD_TESTS=OFF -DEHSERVO_BUILD_RT=OFF -DEHSERVO_BUILD_FUZZ=ON >/dev/null
	cmake --build build/fuzz
	rm -rf build/fuzz/corpus && mkdir -p build/fuzz/corpus
	build/fuzz/fuzz_controller_node -runs=200000 -seed=1 -print_final_stats=1 build/fuzz/corpus cpp/fuzz/corpus \
	  > build/fuzz/fuzz.log 2>&1 || { tail -60 build/fuzz/fuzz.log; exit 1; }
	sed -n '/^Done [0-9]* runs/,$$p' build/fuzz/fuzz.log  # the summary: from libFuzzer's 'Done N runs' on

# The same fuzzer for 10^7 executions (about 5 minutes here), for the record.
fuzz-long:
	CC=clang CXX=clang++ cmake -S . -B build/fuzz -G Ninja -DCMAKE_BUILD_TYPE=RelWithDebInfo \
	  -DEHSERVO_BUILD_TESTS=OFF -DEHSERVO_BUILD_RT=OFF -DEHSERVO_BUILD_FUZZ=ON >/dev/null
	cmake --build build/fuzz
	rm -rf build/fuzz/corpus-long && mkdir -p build/fuzz/corpus-long
	build/fuzz/fuzz_controller_node -runs=10000000 -seed=1 -print_final_stats=1 build/fuzz/corpus-long cpp/fuzz/corpus \
	  > build/fuzz/fuzz-long.log 2>&1 || { tail -60 build/fuzz/fuzz-long.log; exit 1; }
	sed -n '/^Done [0-9]* runs/,$$p' build/fuzz/fuzz-long.log

# The benchmarks: bench/results.{json,md} (about 5 minutes), then memory and time of long runs against their
# simulated duration, 10 s to 1 h: bench/long_runs.{json,md} (about 2 minutes), then Monte Carlo throughput,
# Dask against the bare C++ pool and 1 against 2 workers: bench/montecarlo.{json,md} (about 3 minutes).
bench: setup
	.venv/bin/python bench/run_bench.py
	.venv/bin/python bench/long_runs.py
	.venv/bin/python bench/montecarlo_bench.py

# The 1 h soak of ehservo-rt --sim at 1 kHz with telemetry on: bench/soak.{json,md}.
bench-soak: setup
	.venv/bin/python bench/soak.py --duration 3600

# On two pytest-xdist workers (a test file each at a time: a module's fixtures run once), then the tests
# that must run alone: the VM's (its emulated rig falls behind beside another test) and those marked alone.
test-python:
	.venv/bin/python -m pytest -n 2 --dist loadfile -m "not vm and not alone"
	.venv/bin/python -m pytest -m "vm or alone"

# examples/acceptance/, as a third party runs it: the wheel installed into build/acceptance/venv.
test-acceptance:
	bash scripts/acceptance.sh

# The user documentation as a site (MkDocs, the Python API from the docstrings) into build/docs/site/;
# a warning fails it. Its own virtual environment, build/docs-venv.
docs:
	bash scripts/docs.sh
