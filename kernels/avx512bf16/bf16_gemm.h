// Internal to kernels/avx512bf16/: the AVX512_BF16 kernels that table.cpp puts in the dispatch table.
#pragma once

#include "kernels/kernels.h"

namespace wam::kernels::avx512bf16 {

void bf16_gemm_8x32(const GemmArgs& args);  // bf16_gemm_8x32__avx512bf16

}  // namespace wam::kernels::avx512bf16
