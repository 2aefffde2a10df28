# The Python client's unittest suites. test_client and test_lifecycle start the real semmapd on
# a free loopback port with a temporary data folder; test_wire needs no server. The shared data
# folder is $SEMMAP_DATA_DIR or ../shared/data beside the checkout, as for the C++ tests.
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
    SEMMAP_SOURCE_DIR=${PROJECT_SOURCE_DIR})
foreach(suite test_wire test_client test_lifecycle)
  add_test(NAME python.${suite}
           COMMAND ${SEMMAP_PYTHON3} -m unittest -v ${suite}
           WORKING_DIRECTORY ${CMAKE_CURRENT_SOURCE_DIR})
  set_tests_properties(python.${suite} PROPERTIES
    TIMEOUT 600
    LABELS python
    ENVIRONMENT "${semmap_python_env}")
endforeach()
