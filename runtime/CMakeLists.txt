add_library(wam_runtime STATIC api.cpp bundle.cpp c_api.cpp call_io.cpp engine_runner.cpp gate.cpp policy.cpp policy_runner.cpp reference_runner.cpp)
target_link_libraries(wam_runtime PUBLIC wam_importer wam_engine PRIVATE wam_opencv_core wam_opencv_imgproc)
