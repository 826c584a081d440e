# Kernels: portable code for any x86-64 plus one folder per ISA, each compiled with only its own flags and
# reached only through the dispatch table (kernels/dispatch.cpp). Folders are globbed so that adding a kernel
# file is adding a file; CONFIGURE_DEPENDS re-globs on every build.
file(GLOB portable_sources CONFIGURE_DEPENDS portable/*.cpp)
file(GLOB avx2_sources CONFIGURE_DEPENDS avx2/*.cpp)
file(GLOB avx512_sources CONFIGURE_DEPENDS avx512/*.cpp)
file(GLOB avx512bf16_sources CONFIGURE_DEPENDS avx512bf16/*.cpp)
file(GLOB amx_sources CONFIGURE_DEPENDS amx/*.cpp)

set(avx2_flags -mavx2 -mfma -mf16c)
set(avx512_flags ${avx2_flags} -mavx512f -mavx512bw -mavx512dq -mavx512vl)
set(avx512bf16_flags ${avx512_flags} -mavx512bf16)
set(amx_flags ${avx512bf16_flags} -mamx-tile -mamx-bf16)
set_source_files_properties(${avx2_sources} PROPERTIES COMPILE_OPTIONS "${avx2_flags}")
set_source_files_properties(${avx512_sources} PROPERTIES COMPILE_OPTIONS "${avx512_flags}")
set_source_files_properties(${avx512bf16_sources} PROPERTIES COMPILE_OPTIONS "${avx512bf16_flags}")
set_source_files_properties(${amx_sources} PROPERTIES COMPILE_OPTIONS "${amx_flags}")

add_library(wam_kernels STATIC conv2d.cpp dispatch.cpp pack.cpp
  ${portable_sources} ${avx2_sources} ${avx512_sources} ${avx512bf16_sources} ${amx_sources})
target_link_libraries(wam_kernels PUBLIC wam_base)
