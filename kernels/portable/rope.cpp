// rope over tokens [row_begin, row_end) of x [tokens, heads * 2 * half]: each head's pair (2j, 2j + 1) is
// rotated by the token's angle j, (re, im) -> (re cos - im sin, re sin + im cos). y may alias x.
#include "kernels/portable/portable.h"

namespace wam::kernels::portable {

void rope(const RopeArgs& args) {
  const int64_t half = args.half, width = args.heads * 2 * half;
  for (int64_t t = args.row_begin; t < args.row_end; ++t) {
    const float* cs = args.cos + t * half;
    const float* sn = args.sin + t * half;
    for (int64_t h = 0; h < args.heads; ++h) {
      const float* x = args.x + t * width + h * 2 * half;
      float* y = args.y + t * width + h * 2 * half;
      for (int64_t j = 0; j < half; ++j) {
        const float re = x[2 * j], im = x[2 * j + 1];
        y[2 * j] = re * cs[j] - im * sn[j];
        y[2 * j + 1] = re * sn[j] + im * cs[j];
      }
    }
  }
}

}  // namespace wam::kernels::portable
