# Kernel benchmarks (Google Benchmark): the engine's GEMM and attention kernels against the peers that happen to
# be installed. Every peer is optional; configure says which were found. `scripts/deps --with-bench` installs
# them, `scripts/bench-kernels` builds and runs everything and prints one table.
find_package(benchmark REQUIRED)

add_executable(gemm_bench gemm_bench.cpp bench_common.cpp)
add_executable(attention_bench attention_bench.cpp bench_common.cpp)
foreach(target gemm_bench attention_bench)
  target_link_libraries(${target} PRIVATE wam_kernels wam_engine benchmark::benchmark)
endforeach()

# What the profiler costs on a bundle's plan, with and without it (docs/profiler.md). A plain program.
add_executable(profiler_overhead profiler_overhead.cpp)
target_link_libraries(profiler_overhead PRIVATE wam_runtime CLI11::CLI11)

# The peers get what they would get in a real build for this machine: the Eigen GEMM is a header template, so
# its translation unit is compiled for the host (-march=native) with OpenMP (Eigen::setNbThreads needs it). The
# rest of the bench is compiled like the engine (no -march); the FMA peak probe uses target attributes.
find_package(OpenMP)

# Debian's dnnl-config.cmake demands OpenCL (its GPU runtime) even for a CPU-only user, so oneDNN is found by
# its header and library instead.
find_path(DNNL_INCLUDE_DIR oneapi/dnnl/dnnl.hpp NO_CACHE)
find_library(DNNL_LIBRARY NAMES dnnl NO_CACHE)
if(DNNL_INCLUDE_DIR AND DNNL_LIBRARY AND OpenMP_CXX_FOUND)
  set(dnnl_version "")
  if(EXISTS "${DNNL_INCLUDE_DIR}/oneapi/dnnl/dnnl_version.h")
    file(STRINGS "${DNNL_INCLUDE_DIR}/oneapi/dnnl/dnnl_version.h" dnnl_version_lines REGEX "define DNNL_VERSION_(MAJOR|MINOR|PATCH) ")
    foreach(line IN LISTS dnnl_version_lines)
      string(REGEX MATCH "[0-9]+$" part "${line}")
      list(APPEND dnnl_version_parts "${part}")
    endforeach()
    list(JOIN dnnl_version_parts "." dnnl_version)
  endif()
  message(STATUS "bench: oneDNN ${dnnl_version} found: ${DNNL_LIBRARY}: onednn peer enabled")
  target_sources(gemm_bench PRIVATE peer_onednn.cpp)
  target_include_directories(gemm_bench SYSTEM PRIVATE "${DNNL_INCLUDE_DIR}")
  target_link_libraries(gemm_bench PRIVATE "${DNNL_LIBRARY}" OpenMP::OpenMP_CXX)
  target_compile_definitions(gemm_bench PRIVATE WAM_BENCH_ONEDNN=1)
else()
  message(STATUS "bench: oneDNN not found (Debian: libdnnl-dev; or no OpenMP): onednn peer disabled")
endif()

find_path(OPENBLAS_INCLUDE_DIR cblas.h PATH_SUFFIXES x86_64-linux-gnu/openblas-pthread openblas NO_CACHE)
find_library(OPENBLAS_LIBRARY NAMES openblas NO_CACHE)
if(OPENBLAS_INCLUDE_DIR AND OPENBLAS_LIBRARY AND EXISTS "${OPENBLAS_INCLUDE_DIR}/openblas_config.h")
  # cblas.h may declare cblas_sbgemm while the library was built without it (BUILD_BFLOAT16): test the link.
  include(CheckSymbolExists)
  set(CMAKE_REQUIRED_INCLUDES "${OPENBLAS_INCLUDE_DIR}")
  set(CMAKE_REQUIRED_LIBRARIES "${OPENBLAS_LIBRARY}")
  set(CMAKE_REQUIRED_QUIET ON)
  check_symbol_exists(cblas_sbgemm "cblas.h" WAM_OPENBLAS_HAS_SBGEMM)
  unset(CMAKE_REQUIRED_INCLUDES)
  unset(CMAKE_REQUIRED_LIBRARIES)
  unset(CMAKE_REQUIRED_QUIET)
  set(sbgemm_decl ${WAM_OPENBLAS_HAS_SBGEMM})
  if(sbgemm_decl)
    set(sbgemm_note " (with cblas_sbgemm)")
  else()
    set(sbgemm_note " (without cblas_sbgemm: this build has no bf16 GEMM, so no openblas bf16 rows)")
  endif()
  message(STATUS "bench: OpenBLAS found: ${OPENBLAS_LIBRARY}${sbgemm_note}: openblas peer enabled")
  target_sources(gemm_bench PRIVATE peer_openblas.cpp)
  target_include_directories(gemm_bench SYSTEM PRIVATE "${OPENBLAS_INCLUDE_DIR}")
  target_link_libraries(gemm_bench PRIVATE "${OPENBLAS_LIBRARY}")
  target_compile_definitions(gemm_bench PRIVATE WAM_BENCH_OPENBLAS=1)
  if(sbgemm_decl)
    target_compile_definitions(gemm_bench PRIVATE WAM_BENCH_OPENBLAS_SBGEMM=1)
  endif()
else()
  message(STATUS "bench: OpenBLAS not found (Debian: libopenblas-dev): openblas peer disabled")
endif()

find_package(Eigen3 3.3 CONFIG QUIET NO_MODULE)
if(Eigen3_FOUND AND OpenMP_CXX_FOUND)
  message(STATUS "bench: Eigen ${Eigen3_VERSION} found: eigen peer enabled (-march=native, OpenMP)")
  target_sources(gemm_bench PRIVATE peer_eigen.cpp)
  # GCC 12 reports its own AVX-512 intrinsics (_mm512_undefined_ps) as maybe-uninitialized once Eigen inlines them.
  set_source_files_properties(peer_eigen.cpp PROPERTIES COMPILE_OPTIONS "-march=native;-Wno-maybe-uninitialized;-Wno-uninitialized")
  target_link_libraries(gemm_bench PRIVATE Eigen3::Eigen OpenMP::OpenMP_CXX)
  target_compile_definitions(gemm_bench PRIVATE WAM_BENCH_EIGEN=1)
else()
  message(STATUS "bench: Eigen not found (Debian: libeigen3-dev; or no OpenMP): eigen peer disabled")
endif()
