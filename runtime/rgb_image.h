// 8-bit RGB images as the canvas code passes them: a view of caller memory (rows `row_stride` bytes apart, each
// `width` pixels of R, G, B), and an owned, packed image. Height and width are at least 1 and at most
// kMaxImageSide; runtime/pil_resize.h and runtime/canvas.h check that.
#pragma once

#include <cstddef>
#include <cstdint>
#include <vector>

namespace wam {

// Far above any camera (upstream's are 320 x 240 and 256 x 256), and small enough that every index and
// Pillow's fixed-point sums stay inside int.
constexpr int64_t kMaxImageSide = 16384;

struct RgbView {
  const uint8_t* data = nullptr;
  int64_t height = 0, width = 0;
  int64_t row_stride = 0;  // bytes from the start of one row to the next, at least 3 * width
  const uint8_t* row(int64_t y) const { return data + y * row_stride; }
};

struct RgbImage {
  int64_t height = 0, width = 0;
  std::vector<uint8_t> pixels;  // height x width x 3, rows packed

  RgbImage() = default;
  RgbImage(int64_t h, int64_t w) : height(h), width(w), pixels(size_t(h * w * 3)) {}
  RgbView view() const { return {pixels.data(), height, width, 3 * width}; }
  uint8_t* row(int64_t y) { return pixels.data() + y * 3 * width; }
};

}  // namespace wam
