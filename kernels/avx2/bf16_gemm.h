// Internal to kernels/avx2/: the AVX2 + FMA bf16-weight kernels that table.cpp puts in the dispatch table.
#pragma once

#include "kernels/kernels.h"

namespace wam::kernels::avx2 {

void bf16_gemm_6x16(const GemmArgs& args);  // bf16_gemm_6x16__avx2

}  // namespace wam::kernels::avx2
