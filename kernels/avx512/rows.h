// Internal to kernels/avx512/: the row-wise kernels (norms, rope, activations, add) that table.cpp puts in the
// dispatch table.
#pragma once

#include <cstdint>

#include "kernels/kernels.h"

namespace wam::kernels::avx512 {

void layer_norm(const RowArgs& args);
void rms_norm(const RowArgs& args);
void rope(const RopeArgs& args);
void gelu_tanh(const float* x, float* y, int64_t count);
void silu(const float* x, float* y, int64_t count);
void add(const float* a, const float* b, float* y, int64_t count);

}  // namespace wam::kernels::avx512
