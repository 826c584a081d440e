// bf16_gemm_32x32__amx: C[:, n_begin:n_end] = epilogue(bf16(A) . W^T) on the packed BF16 weight with AMX tiles.
//
// The packed layout [panel][k/2][16][2] is already what TDPBF16PS reads as its B operand: 16 k pairs of one
// panel are 16 rows of 64 bytes, contiguous, so a weight tile is one TILELOADD of 1 KiB with a 64-byte stride
// and nothing is repacked at load or run time. A is rounded to bf16 pairs into the per-thread buffer of
// avx512bf16/bf16_rows.h (row stride a multiple of 16 pairs, zero past k), so an A tile is 16 pairs of up to 16
// rows straight from it.
//
// Block: up to 32 rows (two row tiles) x 32 columns (two panels) = 4 accumulator tiles (tiles.h's roles). Per
// 16 k pairs: 2 A loads, 2 weight loads, 4 TDPBF16PS of 16 x 16 x 32 products each. Row blocks hold whole tiles
// (a_block.h's RowBlocks); within one, rows are split evenly into tiles of at most 16 (M = 33 runs 11 + 11 + 11,
// not 16 + 16 + 1); the configuration is reloaded only when a block's row counts change.
//
// Loop nest: row blocks of at most kMc rows (all of M for the DiT's action tokens: each weight panel is read
// from memory exactly once per call) -> panel pairs of [n_begin, n_end) -> blocks of two row tiles -> all of k.
// A panel pair (k x 64 B) is read once per row block from memory and then from cache for the other row tiles.
// When the k pairs are not a multiple of 16, the last 16-pair step reads the weight from a zero-padded copy:
// the packed panel ends there (the next bytes are the next panel, or past the buffer), and zeros in A would
// not cancel an Inf or NaN read from it.
//
// Every output element is the same chain of TDPBF16PS over k pairs 0, 1, ... whatever the column range, row
// split or M, so column splits across threads give the bytes of one call. Finished tiles are stored to a
// stack buffer and take the bias, epilogue and masked store of the AVX-512 kernels (avx512/epilogue.h).
#include "kernels/amx/bf16_gemm.h"

#include <algorithm>
#include <cstdint>
#include <cstring>
#include <optional>

#include "kernels/a_block.h"
#include "kernels/amx/emulated_tiles.h"
#include "kernels/amx/hardware_tiles.h"
#include "kernels/avx512/epilogue.h"
#include "kernels/avx512bf16/bf16_rows.h"

namespace wam::kernels::amx {
namespace {

using avx512::Out;
using avx512::store_tile;
using avx512bf16::round_rows;

constexpr int64_t kTileRows = 16;   // rows of an A / C tile
constexpr int64_t kTilePairs = 16;  // k pairs of an A / weight tile (64 bytes a row)
constexpr int64_t kMc = 128;        // rows per row block (gemm_scratch_bytes' bound on the A buffer)
constexpr int64_t kCStride = 32;    // floats per row of the stack buffer the C tiles are stored to

TileConfig block_config(int rows0, int rows1) {
  TileConfig c;
  const int rows[2] = {rows0, rows1};
  for (int r = 0; r < 2; ++r) {
    if (rows[r] == 0) continue;
    for (int p = 0; p < 2; ++p) c.rows[c_tile(r, p)] = uint8_t(rows[r]), c.colsb[c_tile(r, p)] = 64;
    c.rows[a_tile(r)] = uint8_t(rows[r]), c.colsb[a_tile(r)] = 64;
  }
  for (int p = 0; p < 2; ++p) c.rows[b_tile(p)] = kTilePairs, c.colsb[b_tile(p)] = 64;
  return c;
}

bool same_config(const TileConfig& x, const TileConfig& y) { return std::memcmp(&x, &y, sizeof(TileConfig)) == 0; }

// One block: RT row tiles of A (a[r], row stride a_stride pairs) times NP panels (b[p]) over `steps` full
// 16-pair steps and, if tail_b is set, one last step with the weights from tail_b[p]; the C tiles go to cbuf.
template <class Tiles, int RT, int NP>
void block(const uint32_t* const (&a)[2], int64_t a_stride, const uint16_t* const (&b)[2], int64_t steps,
           const uint16_t* const (&tail_b)[2], bool tail, float* cbuf) {
  const int64_t a_bytes = a_stride * 4;
  auto step = [&](int64_t s, const uint16_t* const (&w)[2], int64_t w_offset) {
    Tiles::template load_a<0>(a[0] + s * kTilePairs, a_bytes);
    if constexpr (RT > 1) Tiles::template load_a<1>(a[1] + s * kTilePairs, a_bytes);
    Tiles::template load_b<0>(w[0] + w_offset, 64);
    if constexpr (NP > 1) Tiles::template load_b<1>(w[1] + w_offset, 64);
    Tiles::template dot<0, 0>();
    if constexpr (NP > 1) Tiles::template dot<0, 1>();
    if constexpr (RT > 1) Tiles::template dot<1, 0>();
    if constexpr (RT > 1 && NP > 1) Tiles::template dot<1, 1>();
  };
  Tiles::template zero_c<0, 0>();
  if constexpr (NP > 1) Tiles::template zero_c<0, 1>();
  if constexpr (RT > 1) Tiles::template zero_c<1, 0>();
  if constexpr (RT > 1 && NP > 1) Tiles::template zero_c<1, 1>();
  for (int64_t s = 0; s < steps; ++s) step(s, b, s * kTilePairs * 2 * kPanel);
  if (tail) step(steps, tail_b, 0);
  constexpr int64_t c_bytes = kCStride * 4;
  Tiles::template store_c<0, 0>(cbuf, c_bytes);
  if constexpr (NP > 1) Tiles::template store_c<0, 1>(cbuf + kPanel, c_bytes);
  if constexpr (RT > 1) Tiles::template store_c<1, 0>(cbuf + kTileRows * kCStride, c_bytes);
  if constexpr (RT > 1 && NP > 1) Tiles::template store_c<1, 1>(cbuf + kTileRows * kCStride + kPanel, c_bytes);
}

template <class Tiles>
using BlockFn = void (*)(const uint32_t* const (&)[2], int64_t, const uint16_t* const (&)[2], int64_t,
                         const uint16_t* const (&)[2], bool, float*);

// Bias, epilogue and masked store of `rows` rows of cbuf (np panels) to C at (row, col).
template <int NP>
void finish_rows(const GemmArgs& g, const float* cbuf, int64_t rows, int64_t row, int64_t col) {
  for (int64_t i = 0; i < rows; ++i) {
    __m512 acc[1][NP];
    for (int p = 0; p < NP; ++p) acc[0][p] = _mm512_load_ps(cbuf + i * kCStride + p * kPanel);
    store_tile<1, NP>(Out{&g, row + i, col}, acc);
  }
}

template <class Tiles>
void gemm(const GemmArgs& g) {
  if (g.m <= 0 || g.n_end <= g.n_begin) return;
  const uint16_t* w = static_cast<const uint16_t*>(g.w);
  const int64_t pairs = (g.k + 1) / 2;
  const int64_t wps = pairs * 2 * kPanel;                            // uint16 per panel
  const int64_t stride = (pairs + kTilePairs - 1) / kTilePairs * kTilePairs;  // pairs per buffered row of A
  const int64_t steps = pairs / kTilePairs, tail = pairs % kTilePairs;
  const RowBlocks blocks(g.m, kMc, kTileRows);
  uint32_t* abuf = scratch_buffer<uint32_t>(g, static_cast<size_t>(blocks.rows * stride));
  alignas(64) float cbuf[2 * kTileRows * kCStride];
  alignas(64) uint16_t tail_buf[2][kTilePairs * 2 * kPanel];
  const BlockFn<Tiles> blocks_fn[2][2] = {{&block<Tiles, 1, 1>, &block<Tiles, 1, 2>}, {&block<Tiles, 2, 1>, &block<Tiles, 2, 2>}};
  std::optional<TileConfig> current;  // what ldtilecfg last loaded in this call
  for (int64_t m0 = 0; m0 < g.m; m0 += blocks.rows) {
    const int64_t mb = blocks.size(m0);
    const int64_t tiles = (mb + kTileRows - 1) / kTileRows;
    round_rows(g.a + m0 * g.lda, g.lda, mb, g.k, stride, abuf);
    for (int64_t n0 = g.n_begin; n0 < g.n_end; n0 += 2 * kPanel) {
      const int np = g.n_end - n0 > kPanel ? 2 : 1;
      const uint16_t* b[2] = {w + (n0 / kPanel) * wps, w + (n0 / kPanel + np - 1) * wps};
      const uint16_t* tail_b[2] = {tail_buf[0], tail_buf[1]};
      if (tail)
        for (int p = 0; p < np; ++p) {
          const size_t bytes = size_t(tail) * 2 * kPanel * sizeof(uint16_t);
          std::memcpy(tail_buf[p], b[p] + steps * kTilePairs * 2 * kPanel, bytes);
          std::memset(reinterpret_cast<char*>(tail_buf[p]) + bytes, 0, sizeof(tail_buf[p]) - bytes);
        }
      for (int64_t t = 0; t < tiles; t += 2) {
        const int rt = t + 1 < tiles ? 2 : 1;
        int64_t first_row[3];
        for (int r = 0; r <= rt; ++r) first_row[r] = (t + r) * mb / tiles;
        const int rows0 = int(first_row[1] - first_row[0]), rows1 = rt > 1 ? int(first_row[2] - first_row[1]) : 0;
        const TileConfig config = block_config(rows0, rows1);
        if (!current || !same_config(config, *current)) Tiles::configure(config), current = config;
        const uint32_t* a[2] = {abuf + first_row[0] * stride, abuf + (rt > 1 ? first_row[1] : first_row[0]) * stride};
        blocks_fn[rt - 1][np - 1](a, stride, b, steps, tail_b, tail != 0, cbuf);
        for (int r = 0; r < rt; ++r) {
          const float* rows = cbuf + r * kTileRows * kCStride;
          const int64_t count = first_row[r + 1] - first_row[r], row = m0 + first_row[r];
          np > 1 ? finish_rows<2>(g, rows, count, row, n0) : finish_rows<1>(g, rows, count, row, n0);
        }
      }
    }
  }
  if (current) Tiles::release();
}

}  // namespace

void bf16_gemm_32x32(const GemmArgs& args) { gemm<HardwareTiles>(args); }
void bf16_gemm_32x32_emulated(const GemmArgs& args) { gemm<EmulatedTiles>(args); }

}  // namespace wam::kernels::amx
