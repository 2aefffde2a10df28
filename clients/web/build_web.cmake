# Run by the semmap_web target (clients/web/CMakeLists.txt) with SRC, OUT, NPM and NODE set:
# `npm ci` into OUT when the lock file is newer than the last install, then the page and its
# bundle into OUT/dist. When npm fails (offline and nothing cached) the page is left out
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
# The page's script and three.js (with OrbitControls) bundled into one minified ES module by
# esbuild (a devDependency): one request of about 0.5 MB (0.13 MB gzip-compressed, as semmapd
# sends it) instead of three's 1.3 MB module behind an import map. The sources are copied beside
# node_modules first, so that esbuild resolves 'three' there.
file(REMOVE_RECURSE ${OUT}/dist ${OUT}/src)
file(COPY ${SRC}/viewer.js DESTINATION ${OUT}/src)
execute_process(
  COMMAND ${NODE} ${OUT}/node_modules/esbuild/bin/esbuild ${OUT}/src/viewer.js --bundle --minify
          --format=esm --target=es2020 --legal-comments=eof --log-level=warning
          --outfile=${OUT}/dist/viewer.js
  WORKING_DIRECTORY ${OUT} RESULT_VARIABLE rc ERROR_VARIABLE err TIMEOUT 120)
if(NOT rc EQUAL 0)
  message(WARNING "semmap_web: esbuild failed (${rc}); the viewer's page is not built.\n${err}")
  file(REMOVE_RECURSE ${OUT}/dist)
  file(TOUCH ${OUT}/web.stamp)
  return()
endif()
file(COPY ${SRC}/index.html ${SRC}/viewer.css DESTINATION ${OUT}/dist)
file(COPY ${OUT}/node_modules/three/LICENSE DESTINATION ${OUT}/dist/three)
file(TOUCH ${OUT}/web.stamp)
