add_library(wam_graph STATIC ir.cpp dump.cpp builders/blocks.cpp builders/fastwam.cpp)
target_link_libraries(wam_graph PUBLIC wam_base)
