# A control loop in C on the installed engine: cmake -S examples/embed -B B -DCMAKE_PREFIX_PATH=PREFIX.
cmake_minimum_required(VERSION 3.25)
# CXX too: wam's libraries are static C++, so the program links with the C++ runtime.
project(wam_embed_example LANGUAGES C CXX)

find_package(wam 0.1 REQUIRED)

add_executable(embed main.c)
set_target_properties(embed PROPERTIES C_STANDARD 99 C_STANDARD_REQUIRED ON C_EXTENSIONS OFF)
target_compile_options(embed PRIVATE -Wall -Wextra -Werror)
target_link_libraries(embed PRIVATE wam::wam)
