cmake_minimum_required(VERSION 3.18)
# The one place the version is written: pyproject.toml reads it from here
# (scikit-build-core's regex provider), ehservo.__version__, ehservo-rt
# --version and the Debian packages take it from PROJECT_VERSION.
project(ehservo VERSION 0.1.0 LANGUAGES CXX)

option(EHSERVO_BUILD_TESTS "Build the C++ unit tests (doctest, ctest)" ON)
option(EHSERVO_BUILD_PYTHON "Build the pybind11 module ehservo._core" OFF)
option(EHSERVO_BUILD_RT "Build the real-time executable ehservo-rt (Linux)" ON)
option(EHSERVO_BUILD_FUZZ "Build the libFuzzer targets (needs clang)" OFF)
option(EHSERVO_BUILD_BENCH "Build the benchmarks (Google Benchmark, callgrind driver)" OFF)

find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(Threads REQUIRED)  # ehservo-rt's telemetry writer

# The include directory of a header-only dependency found at <found>/<folder>.
# Natively that is <found> itself. A cross compiler must not get the build
# machine's /usr/include on its path (its C library headers would shadow the
# target's), so there the folder is linked into a directory of the build tree.
function(ehservo_header_only_dir out found folder)
  if(CMAKE_CROSSCOMPILING)
    set(stage "${CMAKE_BINARY_DIR}/header_only_deps")
    file(MAKE_DIRECTORY "${stage}")
    if(NOT EXISTS "${stage}/${folder}")
      file(CREATE_LINK "${found}/${folder}" "${stage}/${folder}" SYMBOLIC)
    endif()
    set(${out} "${stage}" PARENT_SCOPE)
  else()
    set(${out} "${found}" PARENT_SCOPE)
  endif()
endfunction()

# Our own targets (not a project that adds this directory): nothing here
# reads libm's errno (results are checked with isfinite), and without it
# sqrt is one instruction. Same bits, a Case 2 run 4 % faster.
#
# And our arithmetic is what the source writes: GCC fuses a·b − c·d into an
# FMA wherever the target has one (aarch64, x86 with -march=native), which
# changes results in the last bits and broke a balanced cylinder's exact
# rest (the arm64 unit tests caught this). Without fusion our own code is the
# same IEEE operations on every architecture; libm's sin, exp, tanh may still
# differ in the last bit between them.
if(CMAKE_CXX_COMPILER_ID MATCHES "GNU|Clang")
  add_compile_options(-fno-math-errno -ffp-contract=off)
endif()

# The real-time library: headers only, on Eigen.
add_library(ehservo INTERFACE)
add_library(ehservo::ehservo ALIAS ehservo)
target_include_directories(ehservo INTERFACE $<BUILD_INTERFACE:${CMAKE_CURRENT_SOURCE_DIR}/cpp/include>)
target_link_libraries(ehservo INTERFACE Eigen3::Eigen)
target_compile_features(ehservo INTERFACE cxx_std_17)
target_compile_definitions(ehservo INTERFACE EHSERVO_VERSION="${PROJECT_VERSION}")

# Setup-time configuration (ehservo/config/): adds toml++, used in
# its header-only form so nothing links against a shared toml++ at run time.
find_path(EHSERVO_TOMLPLUSPLUS_SYSTEM_DIR toml++/toml.h REQUIRED)
ehservo_header_only_dir(EHSERVO_TOMLPLUSPLUS_INCLUDE_DIR "${EHSERVO_TOMLPLUSPLUS_SYSTEM_DIR}" toml++)
add_library(ehservo_config INTERFACE)
add_library(ehservo::config ALIAS ehservo_config)
target_include_directories(ehservo_config SYSTEM INTERFACE ${EHSERVO_TOMLPLUSPLUS_INCLUDE_DIR})
target_compile_definitions(ehservo_config INTERFACE TOML_HEADER_ONLY=1 TOML_ENABLE_FORMATTERS=0)
target_link_libraries(ehservo_config INTERFACE ehservo::ehservo)

# Test support shared by the C++ tests, the fuzzer and the benchmark drivers
# (cpp/testing/): never installed, never part of the library.
add_library(ehservo_testing INTERFACE)
target_include_directories(ehservo_testing INTERFACE ${CMAKE_CURRENT_SOURCE_DIR}/cpp/testing)
target_link_libraries(ehservo_testing INTERFACE ehservo::ehservo)

if(EHSERVO_BUILD_RT)
  add_executable(ehservo-rt apps/ehservo_rt.cpp)
  target_link_libraries(ehservo-rt PRIVATE ehservo::config Threads::Threads)
  target_compile_options(ehservo-rt PRIVATE -Wall -Wextra)
  # Hardened as Debian builds its binaries; -z now also resolves every
  # symbol at start-up, so no lazy binding happens inside the loop.
  target_compile_definitions(ehservo-rt PRIVATE _FORTIFY_SOURCE=2)
  target_compile_options(ehservo-rt PRIVATE -fstack-protector-strong)
  target_link_options(ehservo-rt PRIVATE -Wl,-z,relro -Wl,-z,now)
  if(DEFINED SKBUILD_SCRIPTS_DIR)
    # pip install . puts ehservo-rt on the environment's PATH next to ehservo.
    install(TARGETS ehservo-rt DESTINATION ${SKBUILD_SCRIPTS_DIR})
  else()
    add_subdirectory(packaging)  # the Debian package (make deb)
  endif()
endif()

if(EHSERVO_BUILD_FUZZ)
  add_executable(fuzz_controller_node cpp/fuzz/fuzz_controller_node.cpp)
  target_link_libraries(fuzz_controller_node PRIVATE ehservo::config ehservo_testing)
  target_compile_definitions(fuzz_controller_node PRIVATE
    EHSERVO_RIG_FILE="${PROJECT_SOURCE_DIR}/firmware_config/rig/rig.toml")
  target_compile_options(fuzz_controller_node PRIVATE -g -fsanitize=fuzzer,address,undefined -fno-sanitize-recover=all)
  target_link_options(fuzz_controller_node PRIVATE -fsanitize=fuzzer,address,undefined)
endif()

if(EHSERVO_BUILD_BENCH)
  find_package(benchmark REQUIRED)
  add_executable(bench_steps cpp/bench/bench_steps.cpp)
  target_link_libraries(bench_steps PRIVATE ehservo::config benchmark::benchmark)
  add_executable(callgrind_steps cpp/bench/callgrind_steps.cpp)
  target_link_libraries(callgrind_steps PRIVATE ehservo::config)
  add_executable(callgrind_node cpp/bench/callgrind_node.cpp)
  target_link_libraries(callgrind_node PRIVATE ehservo::config ehservo_testing)
  # ehservo-rt counting every operator new in its loop.
  add_executable(ehservo-rt-counting apps/ehservo_rt.cpp)
  target_link_libraries(ehservo-rt-counting PRIVATE ehservo::config Threads::Threads)
  target_compile_definitions(ehservo-rt-counting PRIVATE EHSERVO_COUNT_ALLOCATIONS)
  foreach(t bench_steps callgrind_steps callgrind_node)
    target_compile_definitions(${t} PRIVATE EHSERVO_CONFIG_DIR="${PROJECT_SOURCE_DIR}/firmware_config")
  endforeach()
endif()

if(EHSERVO_BUILD_TESTS)
  enable_testing()
  add_subdirectory(cpp/tests)
endif()

if(EHSERVO_BUILD_PYTHON)
  add_subdirectory(bindings)
endif()
