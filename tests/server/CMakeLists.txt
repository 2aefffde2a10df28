# Tests of the map server, through a real gRPC server on loopback.
semmap_add_test(server_test
  SOURCES server_test.cpp
  LIBS semmap_server semmap_proto)
