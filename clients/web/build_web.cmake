# Run by the semmap_web target (clients/web/CMakeLists.txt) with SRC, OUT and NPM set: `npm ci`
# into OUT when the lock file is newer than the last install, then the page and three's ES
# module build into OUT/dist. When npm fails (offline and nothing cached) the page is left out
# with a warning and the build goes on; delete OUT/web.stamp to try again.
file(COPY ${SRC}/package.json ${SRC}/package-lock.json DESTINATION ${OUT})
set(done ${OUT}/node_modules/.semmap-npm-ci)
if(NOT EXISTS ${done} OR ${SRC}/package-lock.json IS_NEWER_THAN ${done})
  execute_process(
    COMMAND ${NPM} ci --no-audit --no-fund --ignore-scripts --prefer-offline --loglevel=error
    WORKING_DIRECTORY ${OUT} RESULT_VARIABLE rc OUTPUT_VARIABLE out ERROR_VARIABLE err
    TIMEOUT 600)
  if(NOT rc EQUAL 0)
    message(WARNING "semmap_web: `npm ci` failed (${rc}); the viewer's page is not built and "
                    "semmapd will serve its HTTP API only. Delete ${OUT}/web.stamp to retry.\n${err}")
    file(REMOVE_RECURSE ${OUT}/dist)
    file(TOUCH ${OUT}/web.stamp)
    return()
  endif()
  file(TOUCH ${done})
endif()
set(three ${OUT}/node_modules/three)
file(REMOVE_RECURSE ${OUT}/dist)
file(COPY ${SRC}/index.html ${SRC}/viewer.js ${SRC}/viewer.css DESTINATION ${OUT}/dist)
file(GLOB three_build ${three}/build/three.module.js ${three}/build/three.core.js)
file(COPY ${three_build} ${three}/LICENSE DESTINATION ${OUT}/dist/three)
file(COPY ${three}/examples/jsm/controls/OrbitControls.js
     DESTINATION ${OUT}/dist/three/addons/controls)
file(TOUCH ${OUT}/web.stamp)
