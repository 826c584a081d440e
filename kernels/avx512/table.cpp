// The avx512 entries of the dispatch table (kernels/isa_tables.h).
#include "kernels/avx512/attention.h"
#include "kernels/avx512/bf16_gemm.h"
#include "kernels/avx512/f32_gemm.h"
#include "kernels/avx512/rows.h"
#include "kernels/isa_tables.h"

namespace wam::kernels {

void fill_avx512(KernelTable& table) {
  table.f32_gemm_name = "f32_gemm_8x32__avx512";
  table.f32_gemm = avx512::f32_gemm_8x32;
  table.bf16_gemm_name = "bf16_gemm_8x32__avx512";
  table.bf16_gemm = avx512::bf16_gemm_8x32;
  table.attention_name = "f32_attention_online__avx512";
  table.attention = avx512::attention_online;
  table.layer_norm = avx512::layer_norm;
  table.rms_norm = avx512::rms_norm;
  table.rope = avx512::rope;
  table.gelu_tanh = avx512::gelu_tanh;
  table.silu = avx512::silu;
  table.add = avx512::add;
}

}  // namespace wam::kernels
