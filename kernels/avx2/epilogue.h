// Internal to kernels/avx2/: the end of a GEMM tile shared by the f32 and bf16 GEMMs. A tile of MR rows x one
// 16-column panel (two ymm per row) of fp32 accumulators gets the bias, the epilogue of kernels.h and a store
// of the columns below n_end (masked on a partial panel); the bias, gate and residual are read the same way.
// The activations are vector_math.h's.
//
// In an unnamed namespace, so each including translation unit keeps its own copy, built with its own flags.
#pragma once

#include <immintrin.h>

#include <algorithm>
#include <cstdint>

#include "kernels/avx2/vector_math.h"
#include "kernels/kernels.h"

namespace wam::kernels::avx2 {
namespace {

// Where a tile's accumulators go once its last k chunk is done.
struct Out {
  const GemmArgs* args;
  int64_t row, col;  // the tile's first row and column in C
};

// Adds the bias, applies the epilogue and stores MR x 16 accumulators (acc[r][h]: columns 8h..8h+7) to C,
// columns below n_end only.
template <int MR>
inline void store_tile(const Out& out, __m256 (&acc)[MR][2]) {
  const GemmArgs& g = *out.args;
  const int64_t cols = std::min<int64_t>(16, g.n_end - out.col);
  const bool full = cols == 16;
  const __m256i iota = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  __m256i mask[2];
  for (int h = 0; h < 2; ++h)
    mask[h] = _mm256_cmpgt_epi32(_mm256_set1_epi32(static_cast<int>(cols - 8 * h)), iota);
  const auto load = [&](const float* p, int h) { return full ? _mm256_loadu_ps(p) : _mm256_maskload_ps(p, mask[h]); };
  if (g.epilogue != Epilogue::none && g.bias) {
    for (int h = 0; h < 2; ++h) {
      const __m256 b = load(g.bias + out.col + 8 * h, h);
      for (int r = 0; r < MR; ++r) acc[r][h] = _mm256_add_ps(acc[r][h], b);
    }
  }
  switch (g.epilogue) {
    case Epilogue::none:
    case Epilogue::bias: break;
    case Epilogue::gelu_tanh:
      for (int r = 0; r < MR; ++r)
        for (int h = 0; h < 2; ++h) acc[r][h] = gelu_tanh_ps(acc[r][h]);
      break;
    case Epilogue::silu:
      for (int r = 0; r < MR; ++r)
        for (int h = 0; h < 2; ++h) acc[r][h] = silu_ps(acc[r][h]);
      break;
    case Epilogue::gated_residual:
      for (int h = 0; h < 2; ++h) {
        const __m256 gate = load(g.gate + out.col + 8 * h, h);
        for (int r = 0; r < MR; ++r) {
          const float* res = g.residual + (out.row + r) * g.ldc + out.col + 8 * h;
          acc[r][h] = _mm256_fmadd_ps(gate, acc[r][h], load(res, h));
        }
      }
      break;
    case Epilogue::residual:
      for (int h = 0; h < 2; ++h)
        for (int r = 0; r < MR; ++r) acc[r][h] = _mm256_add_ps(load(g.residual + (out.row + r) * g.ldc + out.col + 8 * h, h), acc[r][h]);
      break;
  }
  for (int r = 0; r < MR; ++r) {
    float* c = g.c + (out.row + r) * g.ldc + out.col;
    for (int h = 0; h < 2; ++h) {
      if (full)
        _mm256_storeu_ps(c + 8 * h, acc[r][h]);
      else
        _mm256_maskstore_ps(c + 8 * h, mask[h], acc[r][h]);
    }
  }
}

}  // namespace
}  // namespace wam::kernels::avx2
