#include "runtime/pil_resize.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

#include "base/error.h"

// Bit-exactness depends on every double operation below being rounded as written: runtime/CMakeLists.txt
// compiles this file with -ffp-contract=off, so that no build (say with -march=native) fuses a multiply and an
// add into an FMA that Pillow's build does not use.

namespace wam {
namespace {

constexpr int kPrecisionBits = 32 - 8 - 2;  // Pillow's PRECISION_BITS: 8 bits of result, 2 of headroom

double triangle(double x) {
  if (x < 0.0) x = -x;
  return x < 1.0 ? 1.0 - x : 0.0;
}

// One axis's filter: output pixel o reads inputs [first[o], first[o] + count[o]) with weights
// k[o * ksize + 0 ..], in Pillow's fixed point.
struct AxisTaps {
  int ksize = 0;
  std::vector<int> first, count;
  std::vector<int32_t> k;
};

AxisTaps axis_taps(int in_size, int out_size) {
  AxisTaps t;
  const double scale = double(in_size) / out_size;
  const double filterscale = std::max(scale, 1.0);
  const double support = 1.0 * filterscale;  // the triangle's support is 1, widened when downscaling
  t.ksize = int(std::ceil(support)) * 2 + 1;
  t.first.resize(size_t(out_size));
  t.count.resize(size_t(out_size));
  t.k.assign(size_t(out_size) * size_t(t.ksize), 0);
  std::vector<double> w(size_t(t.ksize));
  for (int o = 0; o < out_size; ++o) {
    const double center = (o + 0.5) * scale;
    const double ss = 1.0 / filterscale;
    const int xmin = std::max(int(center - support + 0.5), 0);
    const int xmax = std::min(int(center + support + 0.5), in_size) - xmin;
    double sum = 0.0;
    for (int x = 0; x < xmax; ++x) {
      w[size_t(x)] = triangle((double(x + xmin) - center + 0.5) * ss);
      sum += w[size_t(x)];
    }
    int32_t* k = &t.k[size_t(o) * size_t(t.ksize)];
    for (int x = 0; x < xmax; ++x) {
      const double v = sum != 0.0 ? w[size_t(x)] / sum : w[size_t(x)];
      k[x] = v < 0 ? int32_t(-0.5 + v * (1 << kPrecisionBits)) : int32_t(0.5 + v * (1 << kPrecisionBits));
    }
    t.first[size_t(o)] = xmin;
    t.count[size_t(o)] = xmax;
  }
  return t;
}

uint8_t clip8(int32_t acc) { return uint8_t(std::clamp(acc >> kPrecisionBits, 0, 255)); }

// Rows [row0, row0 + out.height) of `in` resampled to out.width columns.
void horizontal_pass(const RgbView& in, int row0, const AxisTaps& t, RgbImage& out) {
  for (int64_t y = 0; y < out.height; ++y) {
    const uint8_t* src = in.row(row0 + y);
    uint8_t* dst = out.row(y);
    for (int64_t o = 0; o < out.width; ++o) {
      const int32_t* k = &t.k[size_t(o) * size_t(t.ksize)];
      const uint8_t* p = src + 3 * int64_t(t.first[size_t(o)]);
      int32_t r = 1 << (kPrecisionBits - 1), g = r, b = r;
      for (int x = 0; x < t.count[size_t(o)]; ++x, p += 3) {
        r += p[0] * k[x];
        g += p[1] * k[x];
        b += p[2] * k[x];
      }
      dst[3 * o + 0] = clip8(r);
      dst[3 * o + 1] = clip8(g);
      dst[3 * o + 2] = clip8(b);
    }
  }
}

// Output row o reads rows first[o] - row0 .. of `in`.
void vertical_pass(const RgbView& in, int row0, const AxisTaps& t, RgbImage& out) {
  for (int64_t o = 0; o < out.height; ++o) {
    const int32_t* k = &t.k[size_t(o) * size_t(t.ksize)];
    const int first = t.first[size_t(o)] - row0, n = t.count[size_t(o)];
    uint8_t* dst = out.row(o);
    for (int64_t c = 0; c < 3 * out.width; ++c) {
      int32_t acc = 1 << (kPrecisionBits - 1);
      for (int y = 0; y < n; ++y) acc += in.row(first + y)[c] * k[y];
      dst[c] = clip8(acc);
    }
  }
}

void check_size(const char* what, int64_t height, int64_t width) {
  if (height < 1 || width < 1 || height > kMaxImageSide || width > kMaxImageSide)
    fail("resize: ", what, " size ", height, " x ", width, " (H x W) is outside 1 .. ", kMaxImageSide, " per side");
}

}  // namespace

RgbImage pil_resize_bilinear(const RgbView& in, int64_t out_height, int64_t out_width) {
  check_size("input", in.height, in.width);
  check_size("output", out_height, out_width);
  if (!in.data || in.row_stride < 3 * in.width) fail("resize: the input's rows are shorter than 3 x its width");
  const bool horizontal = out_width != in.width, vertical = out_height != in.height;
  RgbImage out(out_height, out_width);
  if (!horizontal && !vertical) {
    for (int64_t y = 0; y < out_height; ++y) std::memcpy(out.row(y), in.row(y), size_t(3 * out_width));
    return out;
  }
  const AxisTaps rows = axis_taps(int(in.height), int(out_height));
  if (!horizontal) {
    vertical_pass(in, 0, rows, out);
    return out;
  }
  // The horizontal pass covers only the input rows that the vertical pass reads (all of them when the
  // height does not change: the taps are then the identity).
  const int row0 = rows.first.front(), row_end = rows.first.back() + rows.count.back();
  const AxisTaps cols = axis_taps(int(in.width), int(out_width));
  RgbImage wide(row_end - row0, out_width);
  horizontal_pass(in, row0, cols, vertical ? wide : out);
  if (vertical) vertical_pass(wide.view(), row0, rows, out);
  return out;
}

}  // namespace wam
