add_library(wam_engine STATIC reference_executor.cpp thread_pool.cpp plan.cpp arena.cpp profiler.cpp)
target_link_libraries(wam_engine PUBLIC wam_graph wam_kernels)
