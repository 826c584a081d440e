// gelu_tanh and silu, elementwise over count floats (y may alias x); the same scalar functions the portable
// GEMM epilogues use.
#include "kernels/portable/portable.h"

namespace wam::kernels::portable {

void gelu_tanh(const float* x, float* y, int64_t count) {
  for (int64_t i = 0; i < count; ++i) y[i] = gelu_tanh_scalar(x[i]);
}

void silu(const float* x, float* y, int64_t count) {
  for (int64_t i = 0; i < count; ++i) y[i] = silu_scalar(x[i]);
}

}  // namespace wam::kernels::portable
