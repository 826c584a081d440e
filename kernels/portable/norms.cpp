// layer_norm and rms_norm over rows [row_begin, row_end) of [rows, c], one row at a time and fully (statistics
// first, then the writes, so y may alias x). LayerNorm is two-pass (mean, then the centred variance), then the
// optional affine w, b and the optional modulate (1 + scale), shift, in that order.
#include <cmath>

#include "kernels/portable/portable.h"

namespace wam::kernels::portable {
namespace {

// Sum of f(x[i]) with eight interleaved partial sums (vectorizable, and a fixed order), then the tail.
template <class F>
inline float sum_of(const float* x, int64_t n, F f) {
  float s[8] = {};
  int64_t i = 0;
  for (; i + 8 <= n; i += 8)
    for (int l = 0; l < 8; ++l) s[l] += f(x[i + l]);
  float tail = 0.0f;
  for (; i < n; ++i) tail += f(x[i]);
  return (((s[0] + s[1]) + (s[2] + s[3])) + ((s[4] + s[5]) + (s[6] + s[7]))) + tail;
}

}  // namespace

void layer_norm(const RowArgs& args) {
  const int64_t c = args.c;
  for (int64_t r = args.row_begin; r < args.row_end; ++r) {
    const float* x = args.x + r * c;
    float* y = args.y + r * c;
    const float mean = sum_of(x, c, [](float v) { return v; }) / float(c);
    const float var = sum_of(x, c, [mean](float v) { return (v - mean) * (v - mean); }) / float(c);
    const float inv = 1.0f / std::sqrt(var + args.eps);
    for (int64_t i = 0; i < c; ++i) {
      float v = (x[i] - mean) * inv;
      if (args.weight) v *= args.weight[i];
      if (args.bias) v += args.bias[i];
      if (args.scale) v *= 1.0f + args.scale[i];
      if (args.shift) v += args.shift[i];
      y[i] = v;
    }
  }
}

// x / sqrt(mean(x^2) + eps) * w (a null weight counts as ones).
void rms_norm(const RowArgs& args) {
  const int64_t c = args.c;
  for (int64_t r = args.row_begin; r < args.row_end; ++r) {
    const float* x = args.x + r * c;
    float* y = args.y + r * c;
    const float inv = 1.0f / std::sqrt(sum_of(x, c, [](float v) { return v * v; }) / float(c) + args.eps);
    for (int64_t i = 0; i < c; ++i) y[i] = args.weight ? x[i] * inv * args.weight[i] : x[i] * inv;
  }
}

}  // namespace wam::kernels::portable
