// bf16_gemm_4x16__portable: C[:, n_begin:n_end] = epilogue(bf16(A) . W^T) on the packed BF16 weight
// ([panel][k/2][16][2]). A is rounded to bf16 (nearest even, as the AVX512_BF16 and AMX kernels convert it),
// so every product is exact in fp32; products are accumulated in fp32 in increasing k. This is the bf16 result
// the SIMD bf16 kernels are held to.
#include <cstring>

#include "base/dtype.h"
#include "kernels/portable/gemm_epilogue.h"

namespace wam::kernels::portable {
namespace {

inline float round_to_bf16(float x) { return bf16_to_f32(f32_to_bf16(x)); }

template <int Rows>
struct Bf16Tile {
  static void run(const GemmArgs& args, int64_t row, int64_t panel, float (&acc)[Rows][kPanel]) {
    const int64_t pairs = (args.k + 1) / 2;
    const float* a = args.a + row * args.lda;
    const uint16_t* w = static_cast<const uint16_t*>(args.w) + panel * pairs * kPanel * 2;
    float sum[Rows][kPanel] = {};  // a local array: provably not aliased by a, so it stays in registers
    for (int64_t pair = 0; pair < pairs; ++pair, w += 2 * kPanel) {
      float even[kPanel], odd[kPanel];
      for (int j = 0; j < kPanel; ++j) {
        even[j] = bf16_to_f32(w[2 * j]);
        odd[j] = bf16_to_f32(w[2 * j + 1]);
      }
      const int64_t kk = 2 * pair;
      const bool has_odd = kk + 1 < args.k;  // the last pair of an odd k is half padding: skip it
      for (int r = 0; r < Rows; ++r) {
        const float a0 = round_to_bf16(a[r * args.lda + kk]);
        for (int j = 0; j < kPanel; ++j) sum[r][j] += a0 * even[j];
        if (has_odd) {
          const float a1 = round_to_bf16(a[r * args.lda + kk + 1]);
          for (int j = 0; j < kPanel; ++j) sum[r][j] += a1 * odd[j];
        }
      }
    }
    std::memcpy(acc, sum, sizeof(sum));
  }
};

}  // namespace

void bf16_gemm_4x16(const GemmArgs& args) { gemm_panels<Bf16Tile>(args); }

}  // namespace wam::kernels::portable
