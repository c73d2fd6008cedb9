# C++ unit tests of ehservo (doctest from the system, nothing fetched).
#
# Executables, one concern each:
#   ehservo_unit_tests      the numerical truth of each real-time header
#   ehservo_config_tests    the TOML loader and validator (toml++), and the
#                           CAN node built from a loaded rig
#   ehservo_controller_tests  closed loops: the real-time contract (no heap
#                           use in the step, EIGEN_RUNTIME_NO_MALLOC and a
#                           counting operator new), determinism, PPRC,
#                           the batch runner
#   ehservo_header_tests    every header compiled on its own against only the
#                           subsystems it may use (built by its test, not by
#                           the default build; see below)
#   include_directions/*    the include directions between subsystems
# Warnings are set on these targets only, never globally.

find_package(doctest REQUIRED)
include(doctest)  # doctest_discover_tests; doctestConfig.cmake puts it on the module path
# doctest's headers, by way of ehservo_header_only_dir (CMakeLists.txt): a
# cross build must not get all of /usr/include, which doctest::doctest carries.
find_path(EHSERVO_DOCTEST_SYSTEM_DIR doctest/doctest.h REQUIRED)
ehservo_header_only_dir(EHSERVO_DOCTEST_INCLUDE_DIR "${EHSERVO_DOCTEST_SYSTEM_DIR}" doctest)
add_library(ehservo_doctest INTERFACE)
target_include_directories(ehservo_doctest SYSTEM INTERFACE "${EHSERVO_DOCTEST_INCLUDE_DIR}")

set(EHSERVO_TEST_CONFIG_DIR "${PROJECT_SOURCE_DIR}/firmware_config")
set(EHSERVO_TEST_WARNINGS $<$<OR:$<CXX_COMPILER_ID:GNU>,$<CXX_COMPILER_ID:Clang>,$<CXX_COMPILER_ID:AppleClang>>:-Wall -Wextra>)

# doctest's main, compiled once.
add_library(ehservo_test_main OBJECT test_main.cpp)
target_link_libraries(ehservo_test_main PRIVATE ehservo_doctest)
target_compile_options(ehservo_test_main PRIVATE ${EHSERVO_TEST_WARNINGS})
target_compile_features(ehservo_test_main PRIVATE cxx_std_17)

# ehservo_add_test(<target> SOURCES ... LIBS ... DEFINITIONS ...)
function(ehservo_add_test target)
  cmake_parse_arguments(ARG "" "" "SOURCES;LIBS;DEFINITIONS" ${ARGN})
  add_executable(${target} ${ARG_SOURCES} $<TARGET_OBJECTS:ehservo_test_main>)
  target_link_libraries(${target} PRIVATE ehservo_doctest ${ARG_LIBS})
  target_compile_options(${target} PRIVATE ${EHSERVO_TEST_WARNINGS})
  target_compile_definitions(${target} PRIVATE EHSERVO_CONFIG_DIR="${EHSERVO_TEST_CONFIG_DIR}" ${ARG_DEFINITIONS})
  # One translation unit per executable (a unity build): Eigen and the headers are compiled once, not once per
  # test file, which halves the tests' build (natively and for arm64). Whether each header compiles on its own
  # is the header check's question below, where every header keeps a translation unit of its own.
  set_target_properties(${target} PROPERTIES UNITY_BUILD ON UNITY_BUILD_BATCH_SIZE 0)
  # Each discovered test runs the executable filtered to its one test case.
  # A filter that matches nothing would let doctest exit 0 having run no
  # test, so pass only on doctest's summary of exactly one case run and
  # passed ("." stands for doctest's "|").
  doctest_discover_tests(${target} TEST_PREFIX "${target}/"
    PROPERTIES PASS_REGULAR_EXPRESSION "test cases: +1 . +1 passed . +0 failed")
endfunction()

ehservo_add_test(ehservo_unit_tests
  SOURCES
    test_performance_function.cpp
    test_error_transformation.cpp
    test_discontinuous_projection.cpp
    test_first_order_filter.cpp
    test_extended_state_observer.cpp
    test_slnn.cpp
    test_asymmetric_cylinder.cpp
    test_position_sensor.cpp
    test_reference_trajectory.cpp
    test_pid.cpp
    test_adaptive_robust_law.cpp
    test_simulator.cpp
    test_run_metrics.cpp
    test_turning_phasor.cpp
    test_trajectory_approach.cpp
    test_spsc_ring.cpp
    test_sdo_client.cpp
    test_can_node_parts.cpp
    test_excitation.cpp
  LIBS ehservo::ehservo Threads::Threads)

ehservo_add_test(ehservo_config_tests
  SOURCES test_config.cpp test_controller_node.cpp test_excitation_file.cpp
  LIBS ehservo::config ehservo_testing)

# EIGEN_RUNTIME_NO_MALLOC for the whole executable, so every Eigen
# allocation in it goes through the runtime check; test_controllers.cpp
# routes eigen_assert to a counter, so the check also works under NDEBUG.
ehservo_add_test(ehservo_controller_tests
  SOURCES test_controllers.cpp
  LIBS ehservo::config Threads::Threads
  DEFINITIONS EIGEN_RUNTIME_NO_MALLOC)

# ---- every header on its own, seeing only what its subsystem may ----------
# One generated translation unit per header, including it twice (include
# guard) and nothing else; all linked into one executable, so a non-inline
# definition in a header fails the link too. Each header is compiled against
# an include directory staged for its subsystem (cmake/include_directions.cmake):
# links to the folders it may use and nothing else, so a header that reaches
# another subsystem, directly or through what it includes, does not compile.
# Only config/ gets toml++.
#
# The executable is not part of the default build: the test builds it. A
# header that does not compile on its own is then one failing test (with the
# compiler's message in ctest's output), not a build that stops before any
# test has run.
include(${PROJECT_SOURCE_DIR}/cmake/include_directions.cmake)
set(EHSERVO_INCLUDE_DIR "${PROJECT_SOURCE_DIR}/cpp/include")
file(GLOB_RECURSE EHSERVO_HEADERS RELATIVE "${EHSERVO_INCLUDE_DIR}" CONFIGURE_DEPENDS "${EHSERVO_INCLUDE_DIR}/ehservo/*.hpp")
list(SORT EHSERVO_HEADERS)
set(EHSERVO_CORE_HEADERS "")
foreach(header IN LISTS EHSERVO_HEADERS)
  ehservo_subsystem_of("${header}" sub)
  if(sub STREQUAL "core")
    list(APPEND EHSERVO_CORE_HEADERS "${header}")
  endif()
endforeach()

set(EHSERVO_STAGE_DIR "${CMAKE_CURRENT_BINARY_DIR}/include_stage")
file(REMOVE_RECURSE "${EHSERVO_STAGE_DIR}")
set(EHSERVO_HEADER_DECLS "")
set(EHSERVO_HEADER_CALLS "")
set(EHSERVO_HEADER_OBJECTS "")
list(LENGTH EHSERVO_HEADERS EHSERVO_HEADER_COUNT)
foreach(sub IN LISTS EHSERVO_SUBSYSTEMS)
  # The stage: <stage>/<sub>/ehservo/ with the core headers and the folders
  # of every subsystem <sub> may see, itself included.
  set(stage "${EHSERVO_STAGE_DIR}/${sub}")
  file(MAKE_DIRECTORY "${stage}/ehservo")
  foreach(header IN LISTS EHSERVO_CORE_HEADERS)
    if(NOT sub STREQUAL "core")  # core's own come with the loop below
      file(CREATE_LINK "${EHSERVO_INCLUDE_DIR}/${header}" "${stage}/${header}" SYMBOLIC)
    endif()
  endforeach()
  # One link per file, never per folder: through a linked folder a relative
  # include ("../plant/x.hpp") would reach the real tree.
  foreach(header IN LISTS EHSERVO_HEADERS)
    ehservo_subsystem_of("${header}" of)
    if(of IN_LIST sub OR (of IN_LIST EHSERVO_MAY_INCLUDE_${sub} AND NOT of STREQUAL "core"))
      get_filename_component(dir "${stage}/${header}" DIRECTORY)
      file(MAKE_DIRECTORY "${dir}")
      file(CREATE_LINK "${EHSERVO_INCLUDE_DIR}/${header}" "${stage}/${header}" SYMBOLIC)
    endif()
  endforeach()

  set(sources "")
  foreach(header IN LISTS EHSERVO_HEADERS)
    ehservo_subsystem_of("${header}" of)
    if(NOT of STREQUAL sub)
      continue()
    endif()
    string(MAKE_C_IDENTIFIER "${header}" id)
    set(source "${CMAKE_CURRENT_BINARY_DIR}/self_contained/${id}.cpp")
    file(CONFIGURE OUTPUT "${source}" CONTENT
"// Generated by cpp/tests/CMakeLists.txt: ${header} must compile on its own,
// seeing only what ${sub} may include (cmake/include_directions.cmake).
#include \"${header}\"
#include \"${header}\"  // and a second time: the include guard
int ehservo_self_contained_${id}() { return 1; }
")
    list(APPEND sources "${source}")
    string(APPEND EHSERVO_HEADER_DECLS "int ehservo_self_contained_${id}();\n")
    string(APPEND EHSERVO_HEADER_CALLS "  n += ehservo_self_contained_${id}();\n")
  endforeach()
  if(NOT sources)
    continue()
  endif()
  # -O0: this only has to compile, and it is compiled while the tests run.
  add_library(ehservo_${sub}_headers OBJECT EXCLUDE_FROM_ALL ${sources})
  target_include_directories(ehservo_${sub}_headers PRIVATE "${stage}")
  target_link_libraries(ehservo_${sub}_headers PRIVATE Eigen3::Eigen)
  target_compile_features(ehservo_${sub}_headers PRIVATE cxx_std_17)
  target_compile_options(ehservo_${sub}_headers PRIVATE ${EHSERVO_TEST_WARNINGS} -O0)
  if(sub IN_LIST EHSERVO_TOML_SUBSYSTEMS)
    target_include_directories(ehservo_${sub}_headers SYSTEM PRIVATE ${EHSERVO_TOMLPLUSPLUS_INCLUDE_DIR})
    target_compile_definitions(ehservo_${sub}_headers PRIVATE $<TARGET_PROPERTY:ehservo_config,INTERFACE_COMPILE_DEFINITIONS>)
  endif()
  list(APPEND EHSERVO_HEADER_OBJECTS $<TARGET_OBJECTS:ehservo_${sub}_headers>)
endforeach()
file(CONFIGURE OUTPUT "${CMAKE_CURRENT_BINARY_DIR}/self_contained/main.cpp" CONTENT
"// Generated by cpp/tests/CMakeLists.txt: every header's translation unit is linked.
#include <cstdio>
${EHSERVO_HEADER_DECLS}
int main() {
  int n = 0;
${EHSERVO_HEADER_CALLS}
  std::printf(\"%d of ${EHSERVO_HEADER_COUNT} headers compiled on their own\\n\", n);
  return n == ${EHSERVO_HEADER_COUNT} ? 0 : 1;
}
")
add_executable(ehservo_header_tests EXCLUDE_FROM_ALL "${CMAKE_CURRENT_BINARY_DIR}/self_contained/main.cpp"
               ${EHSERVO_HEADER_OBJECTS})
target_compile_features(ehservo_header_tests PRIVATE cxx_std_17)

set(EHSERVO_KEEP_GOING "")
if(CMAKE_GENERATOR MATCHES "Ninja")
  set(EHSERVO_KEEP_GOING -- -k 0)  # report every header that fails, not the first
elseif(CMAKE_GENERATOR MATCHES "Makefiles")
  set(EHSERVO_KEEP_GOING -- -k)
endif()
# Natively only: whether a header compiles on its own does not depend on the architecture, and the arm64 tree
# compiles the headers through its unit tests and ehservo-rt (the check took two thirds of its ctest run).
if(NOT CMAKE_CROSSCOMPILING)
  add_test(NAME ehservo_header_tests/build
           COMMAND ${CMAKE_COMMAND} --build ${CMAKE_BINARY_DIR} --config $<CONFIG> --target ehservo_header_tests
                   ${EHSERVO_KEEP_GOING})
  set_tests_properties(ehservo_header_tests/build PROPERTIES FIXTURES_SETUP ehservo_header_tests)
  add_test(NAME ehservo_header_tests/link_and_run COMMAND ehservo_header_tests)
  set_tests_properties(ehservo_header_tests/link_and_run PROPERTIES FIXTURES_REQUIRED ehservo_header_tests)
endif()

# ---- the directions, read from the includes themselves -----------------------
# Every violation at once with file, line and what the subsystem may include
# (the staged compile above also catches what comes in through another header).
add_test(NAME include_directions/headers
         COMMAND ${CMAKE_COMMAND} -DINCLUDE_DIR=${EHSERVO_INCLUDE_DIR}
                 -P ${CMAKE_CURRENT_SOURCE_DIR}/check_include_directions.cmake)
# The check of the check: a tree with one header per forbidden direction the
# architecture names (control reaching plant, CAN, sim or config; the plant
# reaching a controller; the node reaching the loader or the simulator;
# toml++ outside config; a relative include around the directions), and one
# allowed header, which must not be flagged.
set(planted "${CMAKE_CURRENT_BINARY_DIR}/include_directions_planted")
file(REMOVE_RECURSE "${planted}")
set(EHSERVO_PLANTED "")
foreach(edge IN ITEMS "control:plant/asymmetric_cylinder.hpp" "control:can/canopen.hpp" "control:sim/simulator.hpp"
                      "control:config/rig_file.hpp" "plant:control/ppnarc.hpp" "can:config/rig_file.hpp"
                      "can:sim/scenario.hpp" "sim:<toml++/toml.h>" "control:\"../plant/disturbance.hpp\"")
  string(REPLACE ":" ";" parts "${edge}")
  list(GET parts 0 from)
  list(GET parts 1 what)
  string(MAKE_C_IDENTIFIER "${what}" id)
  if(what MATCHES "^[<\"]")
    set(line "#include ${what}")
  else()
    set(line "#include \"ehservo/${what}\"")
  endif()
  file(WRITE "${planted}/ehservo/${from}/reaches_${id}.hpp" "#pragma once\n${line}\n")
  list(APPEND EHSERVO_PLANTED "ehservo/${from}/reaches_${id}.hpp")
endforeach()
file(WRITE "${planted}/ehservo/control/allowed.hpp"
     "#pragma once\n#include \"ehservo/types.hpp\"\n#include \"ehservo/control/cylinder_model.hpp\"\n")
add_test(NAME include_directions/planted_violations_are_caught
         COMMAND ${CMAKE_COMMAND} -DINCLUDE_DIR=${planted} "-DEXPECT=${EHSERVO_PLANTED}"
                 -P ${CMAKE_CURRENT_SOURCE_DIR}/check_include_directions.cmake)
