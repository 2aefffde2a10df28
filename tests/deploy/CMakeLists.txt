# deploy/ (deploy/README.md, "What is tested"): python3 scripts over the source tree, the built
# semmapd and semmap, and `cmake --install` of this build tree. A few seconds each; the install
# test copies the two binaries twice into temporary folders.
if(NOT SEMMAP_PYTHON3)
  message(WARNING "no /usr/bin/python3: the Deploy tests are not registered")
  return()
endif()
set(script ${CMAKE_CURRENT_SOURCE_DIR}/deploy_test.py)
add_test(NAME Deploy.SystemdUnitVerifies
         COMMAND ${SEMMAP_PYTHON3} ${script} unit ${PROJECT_SOURCE_DIR} $<TARGET_FILE:semmapd>)
add_test(NAME Deploy.ManifestsAndDockerfileAgreeWithTheConfig
         COMMAND ${SEMMAP_PYTHON3} ${script} manifests ${PROJECT_SOURCE_DIR})
add_test(NAME Deploy.ClusterConfigServesAndSemmapHealthReportsIt
         COMMAND ${SEMMAP_PYTHON3} ${script} health ${PROJECT_SOURCE_DIR}
                 $<TARGET_FILE:semmapd> $<TARGET_FILE:semmap>)
add_test(NAME Deploy.ContainerRuntimePackagesCoverEveryLibrary
         COMMAND ${SEMMAP_PYTHON3} ${script} runtime-packages ${PROJECT_SOURCE_DIR}
                 $<TARGET_FILE:semmapd> $<TARGET_FILE:semmap>)
add_test(NAME Deploy.InstallLaysOutTheDebianTree
         COMMAND ${SEMMAP_PYTHON3} ${script} install ${PROJECT_BINARY_DIR})
set_tests_properties(
  Deploy.SystemdUnitVerifies Deploy.ManifestsAndDockerfileAgreeWithTheConfig
  Deploy.ClusterConfigServesAndSemmapHealthReportsIt
  Deploy.ContainerRuntimePackagesCoverEveryLibrary Deploy.InstallLaysOutTheDebianTree
  PROPERTIES LABELS deploy TIMEOUT 300 SKIP_RETURN_CODE 77
             ENVIRONMENT PYTHONDONTWRITEBYTECODE=1)
# These four check files, scripts and the install layout, nothing a sanitizer could find in the
# C++: the label slow keeps them out of the sanitizer phase of scripts/test (about 25 s there).
# The health test runs semmapd and semmap, so it stays in every phase.
set_tests_properties(
  Deploy.SystemdUnitVerifies Deploy.ManifestsAndDockerfileAgreeWithTheConfig
  Deploy.ContainerRuntimePackagesCoverEveryLibrary Deploy.InstallLaysOutTheDebianTree
  PROPERTIES LABELS "deploy;slow")
