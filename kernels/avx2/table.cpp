// The avx2 entries of the dispatch table (kernels/isa_tables.h).
#include "kernels/avx2/f32_gemm.h"
#include "kernels/isa_tables.h"

namespace wam::kernels {

void fill_avx2(KernelTable& table) {
  table.f32_gemm_name = "f32_gemm_6x16__avx2";
  table.f32_gemm = avx2::f32_gemm_6x16;
}

}  // namespace wam::kernels
