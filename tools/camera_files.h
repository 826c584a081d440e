// Camera image files as the commands take them (`--images P1,P2[,P3]`, in the order of observation.canvas's
// cameras): read once, in order, by runtime/image_file.h's rules (its errors name the file), and kept while the
// views of their pixels are used, by the canvas code (RgbView) or by an engine call (CameraImage).
#pragma once

#include <string>
#include <vector>

#include "runtime/rgb_image.h"
#include "wam/wam.hpp"

namespace wam {

struct CameraFiles {
  std::vector<RgbImage> frames;

  std::vector<RgbView> views() const;
  std::vector<CameraImage> cameras() const;
};

CameraFiles read_camera_files(const std::vector<std::string>& paths);

}  // namespace wam
