# The fuzz targets, and the helper library they share; used by fuzz/CMakeLists.txt (the libFuzzer builds) and
# fuzz/replay.cmake (every build replays the committed corpora and findings through the same target code).
set(WAM_FUZZ_TARGETS safetensors export bundle run_inputs)
if(NOT TARGET wam_fuzz_util)
  add_library(wam_fuzz_util STATIC ${CMAKE_SOURCE_DIR}/fuzz/fuzz_util.cpp)
  target_link_libraries(wam_fuzz_util PUBLIC wam_base)
endif()
