# The web viewer's page (docs/viewer.md): three.js and esbuild from the npm registry, installed
# into the build tree by `npm ci` (package-lock.json pins every package); the page's script and
# three are bundled into <build>/clients/web/dist, the folder semmapd serves at --http-listen.
# Without npm or node, or when `npm ci` fails (no network and nothing in npm's cache), the page is
# skipped with a message and semmapd serves the HTTP API alone. node_modules stays in the build tree.
find_program(SEMMAP_NPM npm)
find_program(SEMMAP_NODE node)
set(SEMMAP_WEB_DIST ${CMAKE_CURRENT_BINARY_DIR}/dist PARENT_SCOPE)
# The sanitizer builds run no browser test (it is labelled slow), so they skip npm's minute.
if(SEMMAP_NPM AND SEMMAP_NODE AND SEMMAP_SANITIZE STREQUAL "")
  set(stamp ${CMAKE_CURRENT_BINARY_DIR}/web.stamp)
  add_custom_command(OUTPUT ${stamp}
    COMMAND ${CMAKE_COMMAND} -DSRC=${CMAKE_CURRENT_SOURCE_DIR} -DOUT=${CMAKE_CURRENT_BINARY_DIR}
            -DNPM=${SEMMAP_NPM} -DNODE=${SEMMAP_NODE} -P ${CMAKE_CURRENT_SOURCE_DIR}/build_web.cmake
    DEPENDS package.json package-lock.json index.html viewer.js viewer.css build_web.cmake
    COMMENT "Web viewer: npm ci (three, esbuild, puppeteer-core), the page bundled into dist"
    VERBATIM)
  add_custom_target(semmap_web ALL DEPENDS ${stamp})
elseif(NOT SEMMAP_NPM OR NOT SEMMAP_NODE)
  message(STATUS "npm or node not found: the web viewer's page is not built (semmapd serves "
                 "its HTTP API only; scripts/install-deps installs nodejs and npm)")
endif()
install(DIRECTORY ${CMAKE_CURRENT_BINARY_DIR}/dist/ DESTINATION ${CMAKE_INSTALL_DATADIR}/semmap/web
        OPTIONAL)
