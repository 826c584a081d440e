// The avx512 entries of the dispatch table (kernels/isa_tables.h).
#include "kernels/avx512/f32_gemm.h"
#include "kernels/isa_tables.h"

namespace wam::kernels {

void fill_avx512(KernelTable& table) {
  table.f32_gemm_name = "f32_gemm_8x32__avx512";
  table.f32_gemm = avx512::f32_gemm_8x32;
}

}  // namespace wam::kernels
