# libFuzzer targets (docs/reliability.md; scripts/fuzz builds and runs them), one per loader a file from
# outside reaches: safetensors reader, export importer, .wamb bundle loader, `wam run`'s input file.
# Configured with WAM_FUZZ=ON only; fuzz/instrument.cmake has already instrumented every library.
# make_seeds writes the seed corpora in fuzz/corpus/ from a `wam synth --preset tiny` export.
include(${CMAKE_CURRENT_SOURCE_DIR}/targets.cmake)
foreach(target ${WAM_FUZZ_TARGETS})
  add_executable(${target}_fuzz ${target}_fuzz.cpp)
  target_link_libraries(${target}_fuzz PRIVATE wam_fuzz_util wam_runtime nlohmann_json::nlohmann_json)
  target_link_options(${target}_fuzz PRIVATE -fsanitize=fuzzer)
endforeach()

add_executable(make_seeds make_seeds.cpp)
target_link_libraries(make_seeds PRIVATE wam_fuzz_util wam_runtime nlohmann_json::nlohmann_json)
