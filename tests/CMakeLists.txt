include(GoogleTest)

# One test binary per stage folder; every test is discovered into ctest.
function(wam_test name)
  cmake_parse_arguments(ARG "" "" "SOURCES;LIBS" ${ARGN})
  add_executable(${name} ${ARG_SOURCES})
  target_link_libraries(${name} PRIVATE ${ARG_LIBS} GTest::gtest GTest::gtest_main)
  target_compile_definitions(${name} PRIVATE
    WAM_TEST_DATA_DIR="${CMAKE_SOURCE_DIR}/tests/data"
    WAM_GOLDEN_DIR="${CMAKE_SOURCE_DIR}/tests/reference/goldens")
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60)
endfunction()

wam_test(importer_test
  SOURCES importer/safetensors_test.cpp importer/lora_test.cpp
  LIBS wam_importer)

wam_test(engine_test
  SOURCES engine/reference_executor_golden_test.cpp
  LIBS wam_runtime nlohmann_json::nlohmann_json)
