// Conv2d as strips of im2col + the dispatched GEMM (kernels/kernels.h). A strip is at most kConvStrip output
// pixels: its patches take kConvStrip * kh * kw * ci floats of scratch (2.9 MB at the Wan2.2 encoder's widest,
// 3x3 over 640 channels), small next to a full im2col (177 MB at its first stage), and large enough that the
// GEMM's row block, and so its reuse of each weight panel, is the same as a Linear's.
#include <algorithm>
#include <cstring>
#include <vector>

#include "kernels/kernels.h"

namespace wam::kernels {

namespace {
// The patches' bytes, rounded to a cache line so that the GEMM's part of the scratch stays 64-byte aligned.
size_t patch_bytes(int64_t k) { return (size_t(kConvStrip * k) * sizeof(float) + 63) / 64 * 64; }
}  // namespace

size_t conv2d_scratch_bytes(int64_t kh, int64_t kw, int64_t ci, int64_t co) {
  const int64_t k = kh * kw * ci;
  return patch_bytes(k) + gemm_scratch_bytes(kConvStrip, k, co);
}

void conv2d(const Conv2dArgs& c, void (*gemm)(const GemmArgs&)) {
  const int64_t k = c.kh * c.kw * c.ci;
  // The GEMM's share of the scratch follows the patches; both from the caller's block when it is large enough
  // (the engine always passes one), else the GEMM falls back to its own thread-local buffer.
  const size_t patches_size = patch_bytes(k);
  thread_local std::vector<float> own;
  float* patches = nullptr;
  if (c.scratch && c.scratch_bytes >= patches_size) {
    patches = static_cast<float*>(c.scratch);
  } else {
    if (own.size() < size_t(kConvStrip * k)) own.resize(size_t(kConvStrip * k));
    patches = own.data();
  }
  const bool direct = c.kh == 1 && c.kw == 1 && c.stride == 1 && c.pad_top == 0 && c.pad_left == 0 && c.ho == c.h && c.wo == c.w;
  for (int64_t m0 = c.m_begin; m0 < c.m_end; m0 += kConvStrip) {
    const int64_t rows = std::min(kConvStrip, c.m_end - m0);
    if (!direct) {
      for (int64_t r = 0; r < rows; ++r) {
        const int64_t oy = (m0 + r) / c.wo, ox = (m0 + r) % c.wo;
        float* row = patches + r * k;
        for (int64_t dy = 0; dy < c.kh; ++dy) {
          const int64_t iy = oy * c.stride - c.pad_top + dy;
          for (int64_t dx = 0; dx < c.kw; ++dx, row += c.ci) {
            const int64_t ix = ox * c.stride - c.pad_left + dx;
            if (iy < 0 || iy >= c.h || ix < 0 || ix >= c.w) std::memset(row, 0, size_t(c.ci) * sizeof(float));
            else std::memcpy(row, c.x + (iy * c.w + ix) * c.ci, size_t(c.ci) * sizeof(float));
          }
        }
      }
    }
    GemmArgs g;
    g.m = rows, g.n = c.co, g.k = k;
    g.a = direct ? c.x + m0 * k : patches;
    g.lda = k;
    g.w = c.weight;
    g.bias = c.bias;
    g.epilogue = c.residual ? Epilogue::residual : c.bias ? Epilogue::bias : Epilogue::none;
    g.residual = c.residual ? c.residual + m0 * c.co : nullptr;
    g.c = c.y + m0 * c.co;
    g.ldc = c.co;
    g.n_begin = 0, g.n_end = c.co;
    if (c.scratch && c.scratch_bytes > patches_size) {
      g.scratch = static_cast<char*>(c.scratch) + patches_size;
      g.scratch_bytes = c.scratch_bytes - patches_size;
    }
    gemm(g);
  }
}

}  // namespace wam::kernels
