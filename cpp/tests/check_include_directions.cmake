# Reads every header under INCLUDE_DIR/ehservo and reports each #include that
# goes against cmake/include_directions.cmake: a subsystem including one it
# may not see, a relative include, a folder that is no subsystem, toml++
# outside config/.
#
#   cmake -DINCLUDE_DIR=cpp/include -P check_include_directions.cmake
#     fails listing every violation (file:line, what it includes, what its
#     subsystem may include).
#   cmake -DINCLUDE_DIR=... -DEXPECT="a.hpp;b.hpp" -P check_include_directions.cmake
#     the check of the check: passes only if exactly these headers (relative
#     to INCLUDE_DIR) violate, each at least once.
cmake_minimum_required(VERSION 3.18)
include(${CMAKE_CURRENT_LIST_DIR}/../../cmake/include_directions.cmake)

if(NOT INCLUDE_DIR)
  message(FATAL_ERROR "give -DINCLUDE_DIR=<the directory holding ehservo/>")
endif()
get_filename_component(INCLUDE_DIR "${INCLUDE_DIR}" ABSOLUTE)
file(GLOB_RECURSE headers RELATIVE "${INCLUDE_DIR}" "${INCLUDE_DIR}/ehservo/*.hpp")
list(SORT headers)

set(violations "")
set(violating "")
foreach(header IN LISTS headers)
  ehservo_subsystem_of("${header}" from)
  set(allowed ${from} ${EHSERVO_MAY_INCLUDE_${from}})
  if(NOT from IN_LIST EHSERVO_SUBSYSTEMS)
    list(APPEND violations "${header}: ehservo/${from}/ is no subsystem of cmake/include_directions.cmake")
    list(APPEND violating "${header}")
    continue()
  endif()
  # One list element per line: ';' and brackets (which CMake lists treat
  # specially) are blanked first; no include line has them.
  file(READ "${INCLUDE_DIR}/${header}" text)
  string(REGEX REPLACE "[][;]" " " text "${text}")
  string(REPLACE "\n" ";" lines "${text}")
  set(n 0)
  foreach(line IN LISTS lines)
    math(EXPR n "${n} + 1")
    if(line MATCHES "^[ \t]*#[ \t]*include[ \t]*[<\"](ehservo/[^>\"]+)[>\"]")
      ehservo_subsystem_of("${CMAKE_MATCH_1}" to)
      if(NOT to IN_LIST allowed)
        string(REPLACE ";" ", " may "${allowed}")
        list(APPEND violations
             "${header}:${n}: includes ${CMAKE_MATCH_1} (${to}), but ${from} may include only ${may}")
        list(APPEND violating "${header}")
      endif()
    elseif(line MATCHES "^[ \t]*#[ \t]*include[ \t]*\"([^\"]+)\"")
      # Every header of the library is included by its ehservo/... path; a
      # relative one ("../plant/x.hpp") would step around the directions.
      list(APPEND violations "${header}:${n}: includes \"${CMAKE_MATCH_1}\": include the library's headers as ehservo/<folder>/<name>")
      list(APPEND violating "${header}")
    elseif(line MATCHES "^[ \t]*#[ \t]*include[ \t]*[<\"]toml\\+\\+/" AND NOT from IN_LIST EHSERVO_TOML_SUBSYSTEMS)
      list(APPEND violations "${header}:${n}: includes toml++, which only config/ may use")
      list(APPEND violating "${header}")
    endif()
  endforeach()
endforeach()
list(REMOVE_DUPLICATES violating)

if(DEFINED EXPECT)
  list(SORT EXPECT)
  list(SORT violating)
  if(NOT violating STREQUAL EXPECT)
    string(REPLACE ";" "\n  " found "${violations}")
    message(FATAL_ERROR "expected violations in: ${EXPECT}\nfound in: ${violating}\n  ${found}")
  endif()
  list(LENGTH violations count)
  message(STATUS "the check found the ${count} planted violations")
  return()
endif()

list(LENGTH headers total)
if(violations)
  list(LENGTH violations count)
  string(REPLACE ";" "\n  " text "${violations}")
  message(FATAL_ERROR "${count} include(s) against the directions of cmake/include_directions.cmake "
                      "(docs/architecture.md):\n  ${text}")
endif()
message(STATUS "${total} headers, every include in its allowed direction")
