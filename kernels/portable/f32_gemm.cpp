// f32_gemm_4x16__portable: C[:, n_begin:n_end] = epilogue(A . W^T) on the packed F32 weight
// ([panel][k][16]), 4 rows x one 16-column panel per tile, fp32 accumulation over k in increasing order.
#include <cstring>

#include "kernels/portable/gemm_epilogue.h"

namespace wam::kernels::portable {
namespace {

// sum[r][j] = sum over kk of a[r][kk] w[kk][j], kk increasing. Plain pointers and a local accumulator array
// (provably not aliased by a or w) let the compiler keep the tile in registers.
template <int Rows>
void f32_tile(const float* a, int64_t lda, const float* w, int64_t k, float (&acc)[Rows][kPanel]) {
  float sum[Rows][kPanel] = {};
  for (int64_t kk = 0; kk < k; ++kk, w += kPanel)
    for (int r = 0; r < Rows; ++r) {
      const float av = a[r * lda + kk];
      for (int j = 0; j < kPanel; ++j) sum[r][j] += av * w[j];
    }
  std::memcpy(acc, sum, sizeof(sum));
}

template <int Rows>
struct F32Tile {
  static void run(const GemmArgs& args, int64_t row, int64_t panel, float (&acc)[Rows][kPanel]) {
    f32_tile<Rows>(args.a + row * args.lda, args.lda, static_cast<const float*>(args.w) + panel * args.k * kPanel, args.k, acc);
  }
};

}  // namespace

void f32_gemm_4x16(const GemmArgs& args) { gemm_panels<F32Tile>(args); }

}  // namespace wam::kernels::portable
