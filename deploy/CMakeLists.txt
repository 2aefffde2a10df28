# deploy/: what an operator installs besides the programs (deploy/README.md). `cmake --install`
# lays the tree out as a Debian package would under the prefix /usr (`cmake --install build
# --prefix /usr`, with DESTDIR for a staging folder):
#   bin/semmapd, bin/semmap                      the server and the CLI
#   lib/python3/dist-packages/semmap             the Python client (clients/python/CMakeLists.txt)
#   lib/systemd/system/semmapd.service           the unit (its paths follow the prefix)
#   lib/sysusers.d/semmap.conf                   the user semmap (systemd-sysusers)
#   /etc/semmap/semmapd.toml                     the example config (never overwritten)
#   share/doc/semmap/                            README.md, docs/*.md, deploy/README.md
# Under another prefix the config goes to <prefix>/etc/semmap and the rest under the prefix.
include(GNUInstallDirs)

install(TARGETS semmapd semmap RUNTIME DESTINATION ${CMAKE_INSTALL_BINDIR})
install(FILES systemd/semmapd.sysusers.conf DESTINATION lib/sysusers.d RENAME semmap.conf)
install(FILES ${PROJECT_SOURCE_DIR}/README.md DESTINATION ${CMAKE_INSTALL_DOCDIR})
install(FILES README.md DESTINATION ${CMAKE_INSTALL_DOCDIR} RENAME deploy.md)
install(DIRECTORY ${PROJECT_SOURCE_DIR}/docs/ DESTINATION ${CMAKE_INSTALL_DOCDIR}
        FILES_MATCHING PATTERN "*.md" PATTERN "*.png")
# The unit and the config file depend on the prefix given to `cmake --install`, so they are
# written at install time (install.cmake).
install(CODE "set(SEMMAP_DEPLOY_SOURCE_DIR \"${CMAKE_CURRENT_SOURCE_DIR}\")")
install(SCRIPT install.cmake)

# `cmake --build build --target semmapd_config`: deploy/semmapd.toml regenerated from the options'
# declarations (semmapd --print-config). ServiceTest.DeployConfigFileIsTheOneGeneratedFromThe-
# Declarations fails while it is stale.
add_custom_target(semmapd_config
  COMMAND $<TARGET_FILE:semmapd> --print-config > ${CMAKE_CURRENT_SOURCE_DIR}/semmapd.toml
  COMMENT "deploy/semmapd.toml from semmapd --print-config")
add_dependencies(semmapd_config semmapd)
