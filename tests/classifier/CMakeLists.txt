add_subdirectory(features)
add_subdirectory(inference)
add_subdirectory(eval)
add_subdirectory(pipeline)
