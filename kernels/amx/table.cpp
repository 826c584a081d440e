// The amx entries of the dispatch table (kernels/isa_tables.h).
#include "kernels/amx/bf16_gemm.h"
#include "kernels/isa_tables.h"

namespace wam::kernels {

void fill_amx(KernelTable& table) {
  table.bf16_gemm_name = "bf16_gemm_32x32__amx";
  table.bf16_gemm = amx::bf16_gemm_32x32;
}

}  // namespace wam::kernels
