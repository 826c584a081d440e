cmake_minimum_required(VERSION 3.25)
project(anystep_wam VERSION 0.1.0 LANGUAGES CXX)

# Release by default: the engine is a product, and the bad-input tests must pass without asserts.
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

set(CMAKE_CXX_STANDARD 20)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
set(CMAKE_CXX_EXTENSIONS OFF)
set(CMAKE_EXPORT_COMPILE_COMMANDS ON)

# No global -march: the default build runs on any x86-64. ISA-specific kernels get their flags per file.
add_compile_options(-Wall -Wextra)
option(WAM_WERROR "Treat warnings as errors" ON)
if(WAM_WERROR)
  add_compile_options(-Werror)
endif()

find_package(Threads REQUIRED)
find_package(nlohmann_json 3 REQUIRED)
find_package(CLI11 REQUIRED)
include(cmake/opencv.cmake)

include_directories(${CMAKE_SOURCE_DIR} ${CMAKE_SOURCE_DIR}/include)

# libFuzzer targets in fuzz/ (scripts/fuzz builds and runs them): clang only; instruments every library.
option(WAM_FUZZ "Build the libFuzzer targets in fuzz/ (clang; the whole build gets ASan + UBSan)" OFF)
if(WAM_FUZZ)
  include(fuzz/instrument.cmake)
endif()

add_subdirectory(base)
add_subdirectory(importer)
add_subdirectory(graph)
add_subdirectory(kernels)
add_subdirectory(engine)
add_subdirectory(runtime)
add_subdirectory(tools)
if(WAM_FUZZ)
  add_subdirectory(fuzz)
endif()

include(CTest)
if(BUILD_TESTING)
  find_package(GTest REQUIRED)
  add_subdirectory(tests)
endif()

# Kernel benchmarks against oneDNN / OpenBLAS / Eigen (bench/; scripts/bench-kernels runs them).
option(WAM_BUILD_BENCH "Build the kernel benchmarks in bench/ (needs Google Benchmark)" ON)
if(WAM_BUILD_BENCH)
  add_subdirectory(bench)
endif()

# cmake --install: headers, libraries, the wam tool and the find_package(wam) package.
include(cmake/install.cmake)
