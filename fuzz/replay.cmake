# Every build (included at the end of tests/CMakeLists.txt) replays each fuzz target's committed corpus
# (fuzz/corpus/<target>/) and its regression inputs (tests/data/fuzz/<target>/: inputs that once were
# findings) through the target's own code with a plain main(), so a finding that comes back fails ctest in the
# Release and sanitizer builds, without clang.
include(${CMAKE_SOURCE_DIR}/fuzz/targets.cmake)
foreach(target ${WAM_FUZZ_TARGETS})
  add_executable(${target}_replay ${CMAKE_SOURCE_DIR}/fuzz/${target}_fuzz.cpp ${CMAKE_SOURCE_DIR}/fuzz/replay_main.cpp)
  target_link_libraries(${target}_replay PRIVATE wam_fuzz_util wam_runtime nlohmann_json::nlohmann_json)
  set(dirs ${CMAKE_SOURCE_DIR}/fuzz/corpus/${target})
  if(EXISTS ${CMAKE_SOURCE_DIR}/tests/data/fuzz/${target})
    list(APPEND dirs ${CMAKE_SOURCE_DIR}/tests/data/fuzz/${target})
  endif()
  add_test(NAME fuzz_replay_${target} COMMAND ${target}_replay ${dirs})
endforeach()
