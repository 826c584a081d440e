// The avx2 entries of the dispatch table (kernels/isa_tables.h).
#include "kernels/avx2/attention.h"
#include "kernels/avx2/bf16_gemm.h"
#include "kernels/avx2/f32_gemm.h"
#include "kernels/avx2/rows.h"
#include "kernels/isa_tables.h"

namespace wam::kernels {

void fill_avx2(KernelTable& table) {
  table.f32_gemm_name = "f32_gemm_6x16__avx2";
  table.f32_gemm = avx2::f32_gemm_6x16;
  table.bf16_gemm_name = "bf16_gemm_6x16__avx2";
  table.bf16_gemm = avx2::bf16_gemm_6x16;
  table.attention_name = "f32_attention_online__avx2";
  table.attention = avx2::attention_online;
  table.layer_norm = avx2::layer_norm;
  table.rms_norm = avx2::rms_norm;
  table.rope = avx2::rope;
  table.gelu_tanh = avx2::gelu_tanh;
  table.silu = avx2::silu;
  table.add = avx2::add;
}

}  // namespace wam::kernels
