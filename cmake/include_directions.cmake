# The directions between the library's subsystems: which folders of
# cpp/include/ehservo/ the headers of each folder may include. A subsystem
# always sees itself. "core" is the few basic headers at the top of
# ehservo/ (types.hpp, turning_phasor.hpp); "umbrella" is ehservo/ehservo.hpp.
# docs/architecture.md shows the same table (a test compares the two); the
# C++ tests hold every header to it (cpp/tests/CMakeLists.txt).
set(EHSERVO_SUBSYSTEMS core plant control sim can rt config umbrella)
set(EHSERVO_MAY_INCLUDE_core "")
set(EHSERVO_MAY_INCLUDE_plant core)
set(EHSERVO_MAY_INCLUDE_control core)
set(EHSERVO_MAY_INCLUDE_sim core plant control)
set(EHSERVO_MAY_INCLUDE_can core control)
set(EHSERVO_MAY_INCLUDE_rt core)
set(EHSERVO_MAY_INCLUDE_config core plant control sim can rt)
set(EHSERVO_MAY_INCLUDE_umbrella core plant control sim can rt)
# The only subsystem that includes toml++ (the others build without it).
set(EHSERVO_TOML_SUBSYSTEMS config)

# The subsystem of a header given relative to cpp/include ("ehservo/x/y.hpp").
function(ehservo_subsystem_of header out)
  if(header STREQUAL "ehservo/ehservo.hpp")
    set(${out} umbrella PARENT_SCOPE)
  elseif(header MATCHES "^ehservo/([^/]+)/")
    set(${out} ${CMAKE_MATCH_1} PARENT_SCOPE)
  else()
    set(${out} core PARENT_SCOPE)
  endif()
endfunction()
