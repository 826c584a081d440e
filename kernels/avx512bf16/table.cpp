// The avx512bf16 entries of the dispatch table (kernels/isa_tables.h).
#include "kernels/avx512bf16/bf16_gemm.h"
#include "kernels/isa_tables.h"

namespace wam::kernels {

void fill_avx512bf16(KernelTable& table) {
  table.bf16_gemm_name = "bf16_gemm_8x32__avx512bf16";
  table.bf16_gemm = avx512bf16::bf16_gemm_8x32;
}

}  // namespace wam::kernels
