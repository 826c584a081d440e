// Kernel tests compare every ISA's table entry with the reference executor's loops on the same op
// (ggml's test-backend-ops habit), and run for every ISA: unsupported ones show as a visible skip.
#pragma once

#include <gtest/gtest.h>

#include <random>
#include <string>
#include <vector>

#include "base/tensor.h"
#include "engine/reference_executor.h"
#include "graph/ir.h"
#include "kernels/amx/bf16_gemm.h"
#include "kernels/kernels.h"
#include "tests/test_util.h"

namespace wam::testing {

// One node of `op` over `inputs` (all bound as graph inputs), run on the reference executor.
inline Tensor reference_op(Op op, const std::vector<Tensor>& inputs, const Attrs& attrs = {}) {
  Graph g("kernel-reference");
  std::vector<ValueId> ids;
  TensorMap bound;
  for (size_t i = 0; i < inputs.size(); ++i) {
    const std::string name = "in" + std::to_string(i);
    ids.push_back(g.add_input(name, inputs[i].dtype(), inputs[i].shape()));
    bound[name] = inputs[i];
  }
  g.add_output("out", g.add_node(op, "op", ids, attrs));
  return run_reference(g, {}, bound).at("out");
}

inline std::vector<float> random_floats(size_t count, uint32_t seed, float lo = -1.0f, float hi = 1.0f) {
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> dist(lo, hi);
  std::vector<float> v(count);
  for (float& x : v) x = dist(rng);
  return v;
}

inline std::vector<kernels::Isa> all_isas() {
  return {kernels::Isa::portable, kernels::Isa::avx2, kernels::Isa::avx512, kernels::Isa::avx512bf16, kernels::Isa::amx};
}

// Use as the first line of a TEST_P over kernels::Isa.
#define WAM_SKIP_UNSUPPORTED_ISA(isa) \
  if (!::wam::kernels::isa_supported(isa)) GTEST_SKIP() << "this host cannot run " << ::wam::kernels::isa_name(isa)

inline std::string isa_test_name(const ::testing::TestParamInfo<kernels::Isa>& info) {
  return std::string(kernels::isa_name(info.param));
}

// The GEMM tests run every ISA's table and "amx_emulated": the amx table with bf16_gemm_32x32__amx's tile
// instructions carried out in software (kernels/amx/emulated_tiles.h), so that the AMX kernel's blocking and
// edges are tested on hosts without AMX. It needs avx512bf16 (A's rounding and the epilogue are AVX-512 code).
struct GemmCase {
  kernels::Isa isa;
  bool emulated_amx = false;
};

inline std::vector<GemmCase> gemm_cases() {
  std::vector<GemmCase> cases;
  for (kernels::Isa isa : all_isas()) cases.push_back({isa, false});
  cases.push_back({kernels::Isa::amx, true});
  return cases;
}

inline bool gemm_case_supported(GemmCase c) {
  return kernels::isa_supported(c.emulated_amx ? kernels::Isa::avx512bf16 : c.isa);
}

inline const kernels::KernelTable& gemm_case_table(GemmCase c) {
  if (!c.emulated_amx) return kernels::kernel_table(c.isa);
  static const kernels::KernelTable emulated = [] {
    kernels::KernelTable t = kernels::kernel_table(kernels::Isa::avx512bf16);
    t.isa = kernels::Isa::amx;
    t.bf16_gemm_name = "bf16_gemm_32x32__amx_emulated";
    t.bf16_gemm = kernels::amx::bf16_gemm_32x32_emulated;
    return t;
  }();
  return emulated;
}

inline std::string gemm_case_name(GemmCase c) {
  return std::string(kernels::isa_name(c.isa)) + (c.emulated_amx ? "_emulated" : "");
}
inline void PrintTo(const GemmCase& c, std::ostream* os) { *os << gemm_case_name(c); }  // in test failure messages
inline std::string gemm_case_test_name(const ::testing::TestParamInfo<GemmCase>& info) { return gemm_case_name(info.param); }

// Use as the first line of a TEST_P over GemmCase.
#define WAM_SKIP_UNSUPPORTED_GEMM_CASE(c) \
  if (!::wam::testing::gemm_case_supported(c)) GTEST_SKIP() << "this host cannot run " << ::wam::testing::gemm_case_name(c)

// The bf16 tolerance of the kernels issue: 0.02 + 0.01 |b| against the fp32 reference.
constexpr double kBf16Atol = 0.02, kBf16Rtol = 0.01;

}  // namespace wam::testing
