// Internal to kernels/: how each ISA's folder contributes to the dispatch tables. Each fill_* overrides the
// entries its ISA implements better; it is called only when the host supports that ISA, and its translation
// units are the only ones compiled with that ISA's flags.
#pragma once

#include "kernels/kernels.h"

namespace wam::kernels {

KernelTable portable_table();          // kernels/portable/
void fill_avx2(KernelTable& table);    // kernels/avx2/
void fill_avx512(KernelTable& table);  // kernels/avx512/
void fill_avx512bf16(KernelTable& table);  // kernels/avx512bf16/
void fill_amx(KernelTable& table);     // kernels/amx/

}  // namespace wam::kernels
