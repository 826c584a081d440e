add_library(wam_runtime STATIC bundle.cpp engine_runner.cpp call_io.cpp reference_runner.cpp schedule.cpp)
target_link_libraries(wam_runtime PUBLIC wam_importer wam_engine)
