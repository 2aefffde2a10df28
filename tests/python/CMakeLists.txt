# The Python client's unittest suites. test_client, test_kitti, test_lifecycle, test_models and
# test_auth (with TLS certificates made by openssl and a token file) start the real
# semmapd on a free loopback port with a temporary data folder; test_wire needs no server. The
# shared data folder is $SEMMAP_DATA_DIR or ../shared/data beside the checkout, as for the C++
# tests.
if(NOT TARGET semmap_python)
  return()  # clients/python said why (Debian's python3 modules or grpc_python_plugin missing)
endif()
set(semmap_python_path
    ${PROJECT_SOURCE_DIR}/clients/python ${PROJECT_BINARY_DIR}/clients/python/gen
    ${CMAKE_CURRENT_SOURCE_DIR})
string(REPLACE ";" ":" semmap_python_path "${semmap_python_path}")
set(semmap_python_env
    PYTHONPATH=${semmap_python_path}
    PYTHONDONTWRITEBYTECODE=1
    SEMMAPD=$<TARGET_FILE:semmapd>
    SEMMAP_CLI=$<TARGET_FILE:semmap>
    SEMMAP_SOURCE_DIR=${PROJECT_SOURCE_DIR})
# test_kitti and test_lifecycle take minutes in the sanitizer build (KITTI frames, dozens of
# dense scans), so they are labelled slow; the server code they run is covered there by the C++
# suites.
foreach(suite test_wire test_client test_kitti test_lifecycle test_models test_auth)
  set(labels python)
  if(suite STREQUAL "test_kitti" OR suite STREQUAL "test_lifecycle")
    list(APPEND labels slow)
    if(NOT SEMMAP_BUILD_SLOW_TESTS)
      continue()
    endif()
  endif()
  add_test(NAME python.${suite}
           COMMAND ${SEMMAP_PYTHON3} -m unittest -v ${suite}
           WORKING_DIRECTORY ${CMAKE_CURRENT_SOURCE_DIR})
  set_tests_properties(python.${suite} PROPERTIES
    TIMEOUT 600
    LABELS "${labels}"
    ENVIRONMENT "${semmap_python_env}")
endforeach()
