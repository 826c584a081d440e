# OpenCV for the gate's visual metric (runtime/gate.cpp) and `wam bench --plot` (tools/bench_plot.cpp).
# Debian ships OpenCV's CMake config only in libopencv-dev, which pulls in every module (VTK, MPI, FFmpeg);
# scripts/deps installs just the -dev packages of the modules used, so the libraries are found directly.
find_path(WAM_OPENCV_INCLUDE_DIR opencv2/core.hpp PATH_SUFFIXES opencv4 REQUIRED)
foreach(module core imgproc imgcodecs)
  find_library(WAM_OPENCV_${module}_LIBRARY opencv_${module} REQUIRED)
  add_library(wam_opencv_${module} UNKNOWN IMPORTED)
  set_target_properties(wam_opencv_${module} PROPERTIES
    IMPORTED_LOCATION "${WAM_OPENCV_${module}_LIBRARY}"
    INTERFACE_INCLUDE_DIRECTORIES "${WAM_OPENCV_INCLUDE_DIR}")
endforeach()
