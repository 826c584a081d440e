// The elementwise kernels over count floats (y may alias an input): gelu_tanh and silu, the same scalar
// functions the portable GEMM epilogues use, and add.
#include "kernels/portable/portable.h"

namespace wam::kernels::portable {

void gelu_tanh(const float* x, float* y, int64_t count) {
  for (int64_t i = 0; i < count; ++i) y[i] = gelu_tanh_scalar(x[i]);
}

void silu(const float* x, float* y, int64_t count) {
  for (int64_t i = 0; i < count; ++i) y[i] = silu_scalar(x[i]);
}

void add(const float* a, const float* b, float* y, int64_t count) {
  for (int64_t i = 0; i < count; ++i) y[i] = a[i] + b[i];
}

}  // namespace wam::kernels::portable
