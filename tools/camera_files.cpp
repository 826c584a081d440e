#include "tools/camera_files.h"

#include "runtime/image_file.h"

namespace wam {

std::vector<RgbView> CameraFiles::views() const {
  std::vector<RgbView> out;
  for (const RgbImage& f : frames) out.push_back(f.view());
  return out;
}

std::vector<CameraImage> CameraFiles::cameras() const {
  std::vector<CameraImage> out;
  for (const RgbImage& f : frames) out.push_back({f.pixels.data(), f.height, f.width, 3 * f.width});
  return out;
}

CameraFiles read_camera_files(const std::vector<std::string>& paths) {
  CameraFiles files;
  for (const std::string& path : paths) files.frames.push_back(read_rgb_image(path));
  return files;
}

}  // namespace wam
