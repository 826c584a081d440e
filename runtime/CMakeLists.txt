add_library(wam_runtime STATIC api.cpp bundle.cpp c_api.cpp call_io.cpp engine_runner.cpp gate.cpp policy.cpp policy_runner.cpp reference_runner.cpp
  canvas.cpp image_file.cpp pil_resize.cpp)
target_link_libraries(wam_runtime PUBLIC wam_importer wam_engine PRIVATE wam_opencv_core wam_opencv_imgproc wam_opencv_imgcodecs)
# Pillow-exact resampling (runtime/pil_resize.h): every double operation rounded as written, never fused (FMA).
set_source_files_properties(pil_resize.cpp PROPERTIES COMPILE_OPTIONS -ffp-contract=off)
