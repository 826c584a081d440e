// Internal to kernels/portable/: the portable kernels that table.cpp puts in the dispatch table, and the scalar
// activations they share. Plain C++ (baseline x86-64, which the compiler may auto-vectorize with SSE2); every
// reduction runs in a fixed order that does not depend on the range a call computes, so any split of the work
// gives the same bytes.
#pragma once

#include <cmath>
#include <cstdint>

#include "kernels/kernels.h"

namespace wam::kernels::portable {

void f32_gemm_4x16(const GemmArgs& args);
void bf16_gemm_4x16(const GemmArgs& args);
void attention(const AttentionArgs& args);
void layer_norm(const RowArgs& args);
void rms_norm(const RowArgs& args);
void rope(const RopeArgs& args);
void gelu_tanh(const float* x, float* y, int64_t count);
void silu(const float* x, float* y, int64_t count);
void add(const float* a, const float* b, float* y, int64_t count);

// 0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3))), as graph/ops.def defines GeluTanh.
inline float gelu_tanh_scalar(float x) {
  constexpr float kSqrt2OverPi = 0.7978845608028654f;
  return 0.5f * x * (1.0f + std::tanh(kSqrt2OverPi * (x + 0.044715f * x * x * x)));
}

// x / (1 + exp(-x)); exp overflowing to inf for x < -88 gives -0, the right limit.
inline float silu_scalar(float x) { return x / (1.0f + std::exp(-x)); }

}  // namespace wam::kernels::portable
