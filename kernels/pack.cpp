// Weight packing (the layout comment of kernels/kernels.h): a Linear weight W [n, k] becomes panels of 16 output
// columns, F32 [panel][k][16] or BF16 [panel][k/2][16][2] (k pairs interleaved, VNNI), zero-padded past n and k.
// Runs once at convert time, so it is written for clarity: one output element per step, in output order.
#include <algorithm>

#include "base/dtype.h"
#include "kernels/kernels.h"

namespace wam::kernels {

int64_t panel_count(int64_t n) { return (n + kPanel - 1) / kPanel; }

size_t packed_f32_elements(int64_t n, int64_t k) { return static_cast<size_t>(panel_count(n) * k * kPanel); }

size_t packed_bf16_elements(int64_t n, int64_t k) {
  return static_cast<size_t>(panel_count(n) * ((k + 1) / 2) * kPanel * 2);
}

void pack_f32(const float* w, int64_t n, int64_t k, float* out) {
  for (int64_t panel = 0; panel < panel_count(n); ++panel)
    for (int64_t kk = 0; kk < k; ++kk)
      for (int64_t j = 0; j < kPanel; ++j) {
        const int64_t col = panel * kPanel + j;
        *out++ = col < n ? w[col * k + kk] : 0.0f;
      }
}

void pack_bf16(const float* w, int64_t n, int64_t k, uint16_t* out) {
  const int64_t pairs = (k + 1) / 2;
  for (int64_t panel = 0; panel < panel_count(n); ++panel)
    for (int64_t pair = 0; pair < pairs; ++pair)
      for (int64_t j = 0; j < kPanel; ++j)
        for (int64_t half = 0; half < 2; ++half) {
          const int64_t col = panel * kPanel + j, kk = 2 * pair + half;
          *out++ = col < n && kk < k ? f32_to_bf16(w[col * k + kk]) : uint16_t{0};
        }
}

size_t gemm_scratch_bytes(int64_t m, int64_t k, int64_t n) {
  // The row blocks of every GEMM kernel hold at most 128 rows; a buffered row of A is k rounded up by < 32
  // floats, a row of parked accumulators 32 floats per pair of panels in the column range. The AVX512_BF16
  // kernel in k chunks holds both: a row of A as bf16 pairs (k / 2 rounded up by < 16) and the parked row.
  const int64_t parked = (n + 31) / 32 * 32;
  const int64_t row = std::max(k + 32, (k + 1) / 2 + 16 + parked);
  return size_t(std::min<int64_t>(m, 128)) * size_t(row) * sizeof(float);
}

}  // namespace wam::kernels
