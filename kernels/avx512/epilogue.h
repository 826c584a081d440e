// Internal to the AVX-512 kernels (kernels/avx512/ and kernels/avx512bf16/, both compiled with at least the
// avx512 flags): the end of a GEMM tile shared by the f32 and bf16 GEMMs. A tile of MR rows x NP 16-column
// panels of fp32 accumulators gets the bias, the epilogue of kernels.h and a masked store of the columns below
// n_end; the bias, gate and residual are read with the same masks. The activations are vector_math.h's.
//
// Everything here is in an unnamed namespace: each including translation unit gets its own copy, compiled with
// its own ISA flags, so the linker can never merge an avx512bf16 build of these functions into the avx512 one
// (or the reverse) the way it merges ordinary inline functions.
#pragma once

#include <immintrin.h>

#include <algorithm>
#include <cstdint>

#include "kernels/avx512/vector_math.h"
#include "kernels/kernels.h"

namespace wam::kernels::avx512 {
namespace {

// Where a tile's accumulators go once its last k chunk is done.
struct Out {
  const GemmArgs* args;
  int64_t row, col;  // the tile's first row and column in C
};

// Adds the bias, applies the epilogue and stores rows x (16 NP) accumulators to C at (out.row, out.col),
// columns below n_end only.
template <int MR, int NP>
inline void store_tile(const Out& out, __m512 (&acc)[MR][NP]) {
  const GemmArgs& g = *out.args;
  __mmask16 mask[NP];
  for (int p = 0; p < NP; ++p) {
    const int64_t cols = std::clamp<int64_t>(g.n_end - out.col - 16 * p, 0, 16);
    mask[p] = static_cast<__mmask16>((1u << cols) - 1u);
  }
  if (g.epilogue != Epilogue::none && g.bias) {
    for (int p = 0; p < NP; ++p) {
      const __m512 b = _mm512_maskz_loadu_ps(mask[p], g.bias + out.col + 16 * p);
      for (int r = 0; r < MR; ++r) acc[r][p] = _mm512_add_ps(acc[r][p], b);
    }
  }
  switch (g.epilogue) {
    case Epilogue::none:
    case Epilogue::bias: break;
    case Epilogue::gelu_tanh:
      for (int r = 0; r < MR; ++r)
        for (int p = 0; p < NP; ++p) acc[r][p] = gelu_tanh_ps(acc[r][p]);
      break;
    case Epilogue::silu:
      for (int r = 0; r < MR; ++r)
        for (int p = 0; p < NP; ++p) acc[r][p] = silu_ps(acc[r][p]);
      break;
    case Epilogue::gated_residual:
      for (int p = 0; p < NP; ++p) {
        const __m512 gate = _mm512_maskz_loadu_ps(mask[p], g.gate + out.col + 16 * p);
        for (int r = 0; r < MR; ++r) {
          const float* res = g.residual + (out.row + r) * g.ldc + out.col + 16 * p;
          acc[r][p] = _mm512_fmadd_ps(gate, acc[r][p], _mm512_maskz_loadu_ps(mask[p], res));
        }
      }
      break;
    case Epilogue::residual:
      for (int p = 0; p < NP; ++p)
        for (int r = 0; r < MR; ++r)
          acc[r][p] = _mm512_add_ps(_mm512_maskz_loadu_ps(mask[p], g.residual + (out.row + r) * g.ldc + out.col + 16 * p), acc[r][p]);
      break;
  }
  for (int r = 0; r < MR; ++r) {
    float* c = g.c + (out.row + r) * g.ldc + out.col;
    for (int p = 0; p < NP; ++p) _mm512_mask_storeu_ps(c + 16 * p, mask[p], acc[r][p]);
  }
}

}  // namespace
}  // namespace wam::kernels::avx512
