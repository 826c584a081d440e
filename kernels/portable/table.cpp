// The portable table: every entry of kernels.h in plain C++, valid on any x86-64, and the base that each ISA's
// fill_* (kernels/isa_tables.h) overrides.
#include "kernels/isa_tables.h"
#include "kernels/portable/portable.h"

namespace wam::kernels {

KernelTable portable_table() {
  KernelTable t{};
  t.isa = Isa::portable;
  t.f32_gemm_name = "f32_gemm_4x16__portable";
  t.f32_gemm = portable::f32_gemm_4x16;
  t.bf16_gemm_name = "bf16_gemm_4x16__portable";
  t.bf16_gemm = portable::bf16_gemm_4x16;
  t.attention_name = "f32_attention__portable";
  t.attention = portable::attention;
  t.layer_norm = portable::layer_norm;
  t.rms_norm = portable::rms_norm;
  t.rope = portable::rope;
  t.gelu_tanh = portable::gelu_tanh;
  t.silu = portable::silu;
  t.add = portable::add;
  return t;
}

}  // namespace wam::kernels
