# Run by `cmake --install` (deploy/CMakeLists.txt): the files whose place or content depends on the
# prefix given then. SEMMAP_DEPLOY_SOURCE_DIR is this folder; DESTDIR (environment) the staging
# root, as for every installed file.
set(prefix "${CMAKE_INSTALL_PREFIX}")
# Debian keeps the configuration of what lives in /usr in /etc (GNUInstallDirs' rule for the
# prefix /usr); anything else keeps it beside its files.
if(prefix STREQUAL "/usr")
  set(sysconf "/etc")
else()
  set(sysconf "${prefix}/etc")
endif()
set(root "$ENV{DESTDIR}")

# The unit, with the paths of this prefix (the file in the source tree names /usr and /etc).
file(READ "${SEMMAP_DEPLOY_SOURCE_DIR}/systemd/semmapd.service" unit)
string(REPLACE "/usr/bin/semmapd" "${prefix}/bin/semmapd" unit "${unit}")
string(REPLACE "/etc/semmap/" "${sysconf}/semmap/" unit "${unit}")
string(REPLACE "/usr/share/doc/semmap/" "${prefix}/share/doc/semmap/" unit "${unit}")
set(unit_dir "${root}${prefix}/lib/systemd/system")
file(MAKE_DIRECTORY "${unit_dir}")
message(STATUS "Installing: ${unit_dir}/semmapd.service")
file(WRITE "${unit_dir}/semmapd.service" "${unit}")
list(APPEND CMAKE_INSTALL_MANIFEST_FILES "${unit_dir}/semmapd.service")

# The example config is a config file: an operator's edited copy is never overwritten; a
# different one is put beside it as semmapd.toml.new to compare.
set(config_dir "${root}${sysconf}/semmap")
set(config "${config_dir}/semmapd.toml")
file(MAKE_DIRECTORY "${config_dir}")
file(READ "${SEMMAP_DEPLOY_SOURCE_DIR}/semmapd.toml" text)
if(EXISTS "${config}")
  file(READ "${config}" old)
  if(NOT old STREQUAL text)
    message(STATUS "Keeping the edited ${config}; the new example is ${config}.new")
    file(WRITE "${config}.new" "${text}")
    list(APPEND CMAKE_INSTALL_MANIFEST_FILES "${config}.new")
  else()
    message(STATUS "Up-to-date: ${config}")
  endif()
else()
  message(STATUS "Installing: ${config}")
  file(WRITE "${config}" "${text}")
  list(APPEND CMAKE_INSTALL_MANIFEST_FILES "${config}")
endif()
