add_library(wam_base STATIC atomic_file.cpp dtype.cpp random.cpp tensor.cpp text_file.cpp)
target_link_libraries(wam_base PUBLIC Threads::Threads)
