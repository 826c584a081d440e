add_library(wam_runtime STATIC api.cpp bundle.cpp c_api.cpp call_io.cpp engine_runner.cpp gate.cpp policy.cpp policy_runner.cpp reference_runner.cpp
  canvas.cpp image_file.cpp pil_resize.cpp)
target_link_libraries(wam_runtime PUBLIC wam_importer wam_engine PRIVATE wam_opencv_core wam_opencv_imgproc wam_opencv_imgcodecs)
# Pillow-exact resampling (runtime/pil_resize.h): every double operation rounded as written, never fused (FMA).
set_source_files_properties(pil_resize.cpp PROPERTIES COMPILE_OPTIONS -ffp-contract=off)

# SHA-256 (runtime/sha256.h) in a library of its own: it is OpenSSL's libcrypto, and wam_runtime is static, so
# even a PRIVATE dependency of it would reach the link line of every embedder of the installed package
# (cmake/install.cmake installs wam_runtime and what it links). The text cache and the labels link it; so
# does the wam tool, through them.
find_package(OpenSSL REQUIRED COMPONENTS Crypto)
add_library(wam_sha256 STATIC sha256.cpp)
target_link_libraries(wam_sha256 PUBLIC wam_base PRIVATE OpenSSL::Crypto)
add_library(wam_text_cache STATIC text_cache.cpp)
target_link_libraries(wam_text_cache PUBLIC wam_importer wam_sha256)

# The scheduler's offline labels (runtime/labels.h, runtime/label_file.h) and their calibration: tools, not
# part of the embedding package.
add_library(wam_labels STATIC labels.cpp label_file.cpp calibrate.cpp)
target_link_libraries(wam_labels PUBLIC wam_runtime wam_sha256 PRIVATE nlohmann_json::nlohmann_json)
