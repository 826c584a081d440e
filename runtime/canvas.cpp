#include "runtime/canvas.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <string>

#include "base/error.h"
#include "runtime/pil_resize.h"

namespace wam {
namespace {

std::string camera_list(const CanvasConfig& canvas) {
  std::string names;
  for (const CanvasCamera& k : canvas.cameras) names += (names.empty() ? "" : ", ") + k.name;
  return names;
}

void check_frame(const CanvasCamera& camera, const RgbView& frame) {
  if (!frame.data || frame.height < 1 || frame.width < 1 || frame.height > kMaxImageSide || frame.width > kMaxImageSide)
    fail("camera \"", camera.name, "\": the image is ", frame.height, " x ", frame.width, " (H x W); expected 1 to ",
         kMaxImageSide, " pixels per side");
  if (frame.row_stride < 3 * frame.width)
    fail("camera \"", camera.name, "\": a row stride of ", frame.row_stride, " bytes is less than 3 x the width ", frame.width);
}

// img[::-1, ::-1]: the same pixels, last row first and each row reversed.
RgbImage rotated180(const RgbView& frame) {
  RgbImage out(frame.height, frame.width);
  for (int64_t y = 0; y < frame.height; ++y) {
    const uint8_t* src = frame.row(frame.height - 1 - y);
    uint8_t* dst = out.row(y);
    for (int64_t x = 0; x < frame.width; ++x) std::memcpy(dst + 3 * x, src + 3 * (frame.width - 1 - x), 3);
  }
  return out;
}

}  // namespace

std::array<int64_t, 2> cover_size(const CanvasCamera& camera, int64_t height, int64_t width) {
  // Python: scale = max(width / src_w, height / src_h); round(src_w * scale), round(src_h * scale), in double.
  const double scale = std::max(double(camera.width) / double(width), double(camera.height) / double(height));
  return {int64_t(std::nearbyint(double(height) * scale)), int64_t(std::nearbyint(double(width) * scale))};
}

RgbImage fit_camera(const CanvasCamera& camera, const RgbView& frame) {
  check_frame(camera, frame);
  RgbImage rotated;
  const RgbView source = camera.rotate180 ? (rotated = rotated180(frame)).view() : frame;
  if (camera.fit == CanvasFit::kStretch) return pil_resize_bilinear(source, camera.height, camera.width);

  const auto [rh, rw] = cover_size(camera, source.height, source.width);
  if (rh < camera.height || rw < camera.width || rh > kMaxImageSide || rw > kMaxImageSide)
    fail("camera \"", camera.name, "\": a ", source.height, " x ", source.width, " image scaled to cover the ",
         camera.height, " x ", camera.width, " tile would be ", rh, " x ", rw, " (at most ", kMaxImageSide, " per side)");
  const RgbImage resized = pil_resize_bilinear(source, rh, rw);
  // Python's // on the non-negative differences: plain integer division.
  const int64_t left = (rw - camera.width) / 2, top = (rh - camera.height) / 2;
  RgbImage tile(camera.height, camera.width);
  for (int64_t y = 0; y < camera.height; ++y)
    std::memcpy(tile.row(y), resized.view().row(top + y) + 3 * left, size_t(3 * camera.width));
  return tile;
}

RgbImage build_canvas(const CanvasConfig& canvas, std::span<const RgbView> frames) {
  const size_t n = canvas.cameras.size();
  if (frames.size() != n) {
    const std::string which = frames.size() < n ? cat("no image for camera \"", canvas.cameras[frames.size()].name, "\"")
                                                : cat(frames.size() - n, " more than the cameras");
    fail("expected ", n, " image", n == 1 ? "" : "s", ", one per camera in this order: ", camera_list(canvas), "; got ",
         frames.size(), " (", which, ")");
  }
  RgbImage out(canvas.height, canvas.width);
  for (size_t i = 0; i < n; ++i) {
    const CanvasCamera& k = canvas.cameras[i];
    const RgbImage tile = fit_camera(k, frames[i]);
    for (int64_t y = 0; y < k.height; ++y)
      std::memcpy(out.row(k.top + y) + 3 * k.left, tile.view().row(y), size_t(3 * k.width));
  }
  return out;
}

void canvas_pixels(const RgbView& canvas, float* out) {
  // fp32 as upstream's `image * (2.0 / 255.0) - 1.0` on a float32 tensor: the Python double scalar becomes a
  // float32, then one rounded multiply and one rounded subtraction. Tabulated for the 256 values.
  const float scale = static_cast<float>(2.0 / 255.0);
  float value[256];
  for (int v = 0; v < 256; ++v) {
    volatile float product = static_cast<float>(v) * scale;  // rounded here, never fused with the subtraction
    value[v] = product - 1.0f;
  }
  const int64_t plane = canvas.height * canvas.width;
  for (int64_t y = 0; y < canvas.height; ++y) {
    const uint8_t* row = canvas.row(y);
    for (int64_t x = 0; x < canvas.width; ++x)
      for (int64_t c = 0; c < 3; ++c) out[c * plane + y * canvas.width + x] = value[row[3 * x + c]];
  }
}

std::vector<float> canvas_pixels(const RgbView& canvas) {
  std::vector<float> out(size_t(3 * canvas.height * canvas.width));
  canvas_pixels(canvas, out.data());
  return out;
}

}  // namespace wam
