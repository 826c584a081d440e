add_library(wam_runtime STATIC api.cpp bundle.cpp c_api.cpp call_io.cpp engine_runner.cpp gate.cpp policy.cpp policy_runner.cpp reference_runner.cpp
  canvas.cpp image_file.cpp pil_resize.cpp)
target_link_libraries(wam_runtime PUBLIC wam_importer wam_engine PRIVATE wam_opencv_core wam_opencv_imgproc wam_opencv_imgcodecs)
# Pillow-exact resampling (runtime/pil_resize.h): every double operation rounded as written, never fused (FMA).
set_source_files_properties(pil_resize.cpp PROPERTIES COMPILE_OPTIONS -ffp-contract=off)

# The text cache (runtime/text_cache.h) in a library of its own: it hashes prompts with OpenSSL's libcrypto, and
# wam_runtime is static, so even a PRIVATE dependency of it would reach the link line of every embedder of the
# installed package (cmake/install.cmake installs wam_runtime and what it links). The wam tool links this.
find_package(OpenSSL REQUIRED COMPONENTS Crypto)
add_library(wam_text_cache STATIC text_cache.cpp)
target_link_libraries(wam_text_cache PUBLIC wam_importer PRIVATE OpenSSL::Crypto)
