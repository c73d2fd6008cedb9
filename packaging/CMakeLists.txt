# The Debian package of ehservo-rt (CPack's DEB generator), for the build's
# target architecture: amd64 natively, arm64 with aarch64-linux-gnu.cmake.
# `make deb` builds both and checks them with lintian.
#
#   /usr/bin/ehservo-rt
#   /usr/share/ehservo/rig/            the shipped rig files and the devices' EDS
#   /etc/ehservo/rig.toml, scenario.toml   the example rig (conffiles)
#   /lib/systemd/system/ehservo-rt@.service (runs as the system user ehservo, made by postinst)
#   /lib/udev/rules.d/60-ehservo-rt.rules  the group ehservo may hold the CPU latency request
#   /usr/share/man/man1/ehservo-rt.1.gz, /usr/share/doc/ehservo-rt/

set(EHSERVO_PACKAGE_MAINTAINER "The ehservo developers <ehservo@example.org>"
    CACHE STRING "Maintainer field of the Debian package (who answers for it on your machines)")

install(TARGETS ehservo-rt RUNTIME DESTINATION bin)
file(GLOB EHSERVO_RIG_FILES "${PROJECT_SOURCE_DIR}/firmware_config/rig/*.toml"
                            "${PROJECT_SOURCE_DIR}/firmware_config/rig/*.eds")
install(FILES ${EHSERVO_RIG_FILES} DESTINATION share/ehservo/rig)
install(FILES "${PROJECT_SOURCE_DIR}/firmware_config/rig/rig.toml" "${PROJECT_SOURCE_DIR}/firmware_config/rig/scenario.toml"
        DESTINATION /etc/ehservo)
install(FILES ehservo-rt@.service DESTINATION /lib/systemd/system)
install(FILES 60-ehservo-rt.rules DESTINATION /lib/udev/rules.d)

# The changelog and the man page, compressed as Debian wants (gzip -9n: no
# name, no time stamp). The changelog's date is the source's last commit, so
# the same commit gives the same package.
find_package(Git QUIET)
set(EHSERVO_SOURCE_REVISION "(no git)")
if(GIT_FOUND)
  execute_process(COMMAND ${GIT_EXECUTABLE} log -1 --format=%aD WORKING_DIRECTORY ${PROJECT_SOURCE_DIR}
                  OUTPUT_VARIABLE EHSERVO_CHANGELOG_DATE OUTPUT_STRIP_TRAILING_WHITESPACE ERROR_QUIET)
  execute_process(COMMAND ${GIT_EXECUTABLE} rev-parse --short=12 HEAD WORKING_DIRECTORY ${PROJECT_SOURCE_DIR}
                  OUTPUT_VARIABLE EHSERVO_SOURCE_REVISION OUTPUT_STRIP_TRAILING_WHITESPACE ERROR_QUIET)
endif()
if(NOT EHSERVO_CHANGELOG_DATE)
  string(TIMESTAMP EHSERVO_CHANGELOG_DATE "%a, %d %b %Y %H:%M:%S +0000" UTC)
endif()
set(CPACK_PACKAGE_CONTACT "${EHSERVO_PACKAGE_MAINTAINER}")
configure_file(changelog.in "${CMAKE_CURRENT_BINARY_DIR}/changelog" @ONLY)
find_program(EHSERVO_GZIP gzip REQUIRED)
foreach(doc changelog ehservo-rt.1)
  if(doc STREQUAL "changelog")
    set(source "${CMAKE_CURRENT_BINARY_DIR}/changelog")
  else()
    set(source "${CMAKE_CURRENT_SOURCE_DIR}/${doc}")
  endif()
  add_custom_command(OUTPUT "${CMAKE_CURRENT_BINARY_DIR}/${doc}.gz"
                     COMMAND ${EHSERVO_GZIP} -9n -c "${source}" > "${CMAKE_CURRENT_BINARY_DIR}/${doc}.gz"
                     DEPENDS "${source}" VERBATIM)
  list(APPEND EHSERVO_PACKAGE_DOCS "${CMAKE_CURRENT_BINARY_DIR}/${doc}.gz")
endforeach()
add_custom_target(ehservo_package_docs ALL DEPENDS ${EHSERVO_PACKAGE_DOCS})
install(FILES "${CMAKE_CURRENT_BINARY_DIR}/changelog.gz" copyright DESTINATION share/doc/ehservo-rt)
install(FILES "${CMAKE_CURRENT_BINARY_DIR}/ehservo-rt.1.gz" DESTINATION share/man/man1)

# Debian's name of the target architecture.
if(CMAKE_SYSTEM_PROCESSOR MATCHES "^(aarch64|arm64)$")
  set(EHSERVO_DEB_ARCH arm64)
elseif(CMAKE_SYSTEM_PROCESSOR MATCHES "^(x86_64|AMD64|amd64)$")
  set(EHSERVO_DEB_ARCH amd64)
else()
  message(FATAL_ERROR "no Debian architecture known for CMAKE_SYSTEM_PROCESSOR ${CMAKE_SYSTEM_PROCESSOR}")
endif()

set(CPACK_GENERATOR DEB)
set(CPACK_PACKAGE_NAME ehservo-rt)
set(CPACK_PACKAGE_VERSION "${PROJECT_VERSION}")
set(CPACK_PACKAGING_INSTALL_PREFIX /usr)
set(CPACK_STRIP_FILES ON)
set(CPACK_PACKAGE_DESCRIPTION_SUMMARY "position controller of a hydraulic cylinder on CANopen")
set(CPACK_DEBIAN_PACKAGE_DESCRIPTION
    "ehservo-rt runs the prescribed-performance neural adaptive robust controller\n"
    "of a valve-controlled asymmetric hydraulic cylinder in a fixed-period\n"
    "real-time loop. It is the NMT master and SYNC producer of a CANopen network\n"
    "on SocketCAN: a CiA 408 proportional valve, a position sensor and two\n"
    "pressure transducers. Faults latch the valve's safe state. A systemd unit,\n"
    "ehservo-rt@.service, runs one rig file per instance.")
string(REPLACE ";" "" CPACK_DEBIAN_PACKAGE_DESCRIPTION "${CPACK_DEBIAN_PACKAGE_DESCRIPTION}")
set(CPACK_DEBIAN_PACKAGE_ARCHITECTURE ${EHSERVO_DEB_ARCH})
set(CPACK_DEBIAN_PACKAGE_SECTION misc)
set(CPACK_DEBIAN_PACKAGE_PRIORITY optional)
set(CPACK_DEBIAN_FILE_NAME DEB-DEFAULT)
# The libraries ehservo-rt links (libc, libstdc++, libgcc_s), at the versions
# of Debian 12's toolchain that built it. dpkg-shlibdeps would compute them,
# but it cannot read a cross-built binary.
# tests/test_packages.py checks this line against dpkg-shlibdeps on the amd64
# package and against the symbol versions the arm64 binary needs. adduser:
# postinst makes the system user.
set(EHSERVO_SHLIB_DEPENDS "libc6 (>= 2.34), libgcc-s1 (>= 3.0), libstdc++6 (>= 11)")
set(CPACK_DEBIAN_PACKAGE_DEPENDS "${EHSERVO_SHLIB_DEPENDS}, adduser")
set(CPACK_DEBIAN_PACKAGE_CONTROL_EXTRA conffiles postinst prerm postrm)
list(TRANSFORM CPACK_DEBIAN_PACKAGE_CONTROL_EXTRA PREPEND "${CMAKE_CURRENT_SOURCE_DIR}/")
set(CPACK_DEBIAN_PACKAGE_CONTROL_STRICT_PERMISSION ON)
include(CPack)
