// Internal to kernels/amx/: the AMX kernels that table.cpp puts in the dispatch table, and the same kernel over
// emulated tiles (emulated_tiles.h) for the tests of hosts without AMX.
#pragma once

#include "kernels/kernels.h"

namespace wam::kernels::amx {

void bf16_gemm_32x32(const GemmArgs& args);           // bf16_gemm_32x32__amx: needs Isa::amx
void bf16_gemm_32x32_emulated(const GemmArgs& args);  // the same blocking, tile instructions in software:
                                                      // needs Isa::avx512bf16 (A's rounding, the epilogue)

}  // namespace wam::kernels::amx
