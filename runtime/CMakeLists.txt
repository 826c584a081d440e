add_library(wam_runtime STATIC call_io.cpp reference_runner.cpp schedule.cpp)
target_link_libraries(wam_runtime PUBLIC wam_importer wam_engine)
