// Internal to kernels/avx512/: the AVX-512 (F/BW/DQ/VL) bf16-weight kernels that table.cpp puts in the
// dispatch table.
#pragma once

#include "kernels/kernels.h"

namespace wam::kernels::avx512 {

void bf16_gemm_8x32(const GemmArgs& args);  // bf16_gemm_8x32__avx512

}  // namespace wam::kernels::avx512
