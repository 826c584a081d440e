add_library(wam_engine STATIC reference_executor.cpp thread_pool.cpp)
target_link_libraries(wam_engine PUBLIC wam_graph)
