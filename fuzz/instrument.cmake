# WAM_FUZZ=ON (top-level CMakeLists.txt): every library is built with libFuzzer's coverage instrumentation and
# ASan + UBSan, so the fuzzer sees and checks the loaders' code, not only the targets. UBSan does not recover:
# undefined behaviour aborts the input and counts as a finding. Included before any library is defined.
if(NOT CMAKE_CXX_COMPILER_ID STREQUAL "Clang")
  message(FATAL_ERROR "WAM_FUZZ=ON needs clang with libFuzzer (Debian clang + libclang-rt-14-dev): "
                      "configure with -DCMAKE_CXX_COMPILER=clang++")
endif()
add_compile_options(-fsanitize=fuzzer-no-link,address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer -g)
add_link_options(-fsanitize=address,undefined)
