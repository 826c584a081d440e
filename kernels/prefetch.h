// Internal to the AVX-512 GEMM kernels (fp32 and both bf16-weight ones): what a tile prefetches while it runs,
// and the table of tile instances by panels, prefetch and rows.
// A panel pair's first tile brings the pair's weights in from memory, prefetching its own panels some k steps
// ahead into L1; every later tile reads the pair from L2 and would leave memory idle, so each prefetches an
// equal share of the next pair's weights into L2 instead. The next pair's first tile then finds its weights in
// L2 rather than waiting on memory: at M = 32 with cold weights on Zen 5, 6-22% faster (docs/performance.md).
// Not with fewer than two later tiles (M <= 16: one tile fetching a whole pair ran 2-11% slower with warm
// weights), nor past kMaxPairBytes (two fp32 pairs at k = 3072 fill a 1 MiB L2 and evict the current pair:
// 15-20% slower with warm weights).
//
// In an unnamed namespace, as kernels/avx512/epilogue.h: each kernel translation unit keeps its own copy.
#pragma once

#include <immintrin.h>

#include <algorithm>
#include <array>
#include <cstdint>
#include <utility>

#include "kernels/kernels.h"

namespace wam::kernels {
namespace {

// kAhead: the tile's own panels, some steps ahead (each kernel issues those); kNext: one line of the next pair
// per k step, from NextPair::start.
enum Prefetch { kNone, kAhead, kNext, kPrefetches };

constexpr int64_t kMaxPairBytes = 256 << 10;  // a quarter of Zen 5's L2 (fp32 up to k = 2048, bf16 to 4096)

// The next panel pair's weights split over the later tiles of the current one.
struct NextPair {
  const char* weights = nullptr;  // the next pair's first byte; null when it is not prefetched
  int64_t share = 0;              // bytes per later tile
  int64_t step = 0;               // bytes per k step: at most 64, so one line per step covers the share

  // The current pair starts at `pair` (whole panels of panel_bytes, contiguous), has `tiles` tiles of `steps`
  // k steps each, and is followed by `panels` panels of the same range (0 past its end: no prefetch).
  NextPair(const void* pair, int64_t panel_bytes, int64_t panels, int64_t tiles, int64_t steps) {
    if (panels <= 0 || tiles < 3 || steps <= 0 || 2 * panel_bytes > kMaxPairBytes) return;
    weights = static_cast<const char*>(pair) + 2 * panel_bytes;
    share = panels * panel_bytes / (tiles - 1);
    step = (share + steps - 1) / steps;
  }
  Prefetch mode(int64_t tile) const { return tile == 0 ? kAhead : weights ? kNext : kNone; }
  const char* start(int64_t tile) const { return tile > 0 && weights ? weights + (tile - 1) * share : nullptr; }
};

// Panels of the pair after the one at column n0 within [n0, n_end): 0, 1 or 2.
inline int64_t next_pair_panels(int64_t n0, int64_t n_end) {
  return std::clamp<int64_t>((n_end - n0 - 32 + kPanel - 1) / kPanel, 0, 2);
}

// The kNext prefetch of k step kk (a no-op for kNone and kAhead).
template <Prefetch PF>
inline void prefetch_next(const char* next, int64_t kk, int64_t step) {
  if constexpr (PF == kNext) _mm_prefetch(next + kk * step, _MM_HINT_T1);
}

// A kernel's table of tiles, kTiles[np - 1][prefetch][mr - 1] for NP = 1, 2 panels and MR = 1..max_rows, from
// Tile<MR, NP, PF>::fn, a kernel's one-line handle on its tile function template.
template <template <int, int, Prefetch> class Tile, int NP, Prefetch PF, int... R>
constexpr auto tile_rows(std::integer_sequence<int, R...>) {
  return std::array{Tile<R + 1, NP, PF>::fn...};
}
template <template <int, int, Prefetch> class Tile, int kMaxRows, int NP, int... P>
constexpr auto tile_prefetches(std::integer_sequence<int, P...>) {
  return std::array{tile_rows<Tile, NP, Prefetch(P)>(std::make_integer_sequence<int, kMaxRows>{})...};
}
template <template <int, int, Prefetch> class Tile, int kMaxRows>
constexpr auto tile_table() {
  return std::array{tile_prefetches<Tile, kMaxRows, 1>(std::make_integer_sequence<int, kPrefetches>{}),
                    tile_prefetches<Tile, kMaxRows, 2>(std::make_integer_sequence<int, kPrefetches>{})};
}

}  // namespace
}  // namespace wam::kernels
