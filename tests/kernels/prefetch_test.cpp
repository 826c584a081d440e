// The next-pair prefetch of the AVX-512 GEMM kernels (kernels/prefetch.h): the later tiles' prefetches, as the
// kernels issue them, must reach every line of the next pair, and no tile may prefetch when there is nothing to.
#include "kernels/prefetch.h"

#include <gtest/gtest.h>

#include <set>
#include <vector>

namespace wam::kernels {
namespace {

// The lines (64-byte offsets from the next pair's start) that the later tiles prefetch: one per k step.
std::set<int64_t> prefetched_lines(const NextPair& next, int64_t tiles, int64_t steps) {
  std::set<int64_t> lines;
  for (int64_t ti = 1; ti < tiles; ++ti) {
    const Prefetch mode = next.mode(ti);
    for (int64_t kk = 0; kk < steps; ++kk) {
      const int64_t at = next.start(ti) + kk * next.step - next.weights;
      if (mode == kNext) lines.insert(at / 64);
    }
  }
  return lines;
}

TEST(NextPairPrefetch, TheLaterTilesReachEveryLineOfTheNextPair) {
  const std::vector<char> storage(4 * kMaxPairBytes);  // only addresses within it are formed, never read
  const char* weights = storage.data();
  // Per k step a panel holds one 64-byte line (16 fp32 columns, or 16 bf16 column pairs).
  for (int64_t steps : {1, 7, 64, 512, 1537, 2048})
    for (int64_t tiles : {3, 4, 5, 8, 15, 16})
      for (int64_t panels : {1, 2}) {
        const int64_t panel_bytes = steps * 64;
        const NextPair next(weights, panel_bytes, panels, tiles, steps);
        ASSERT_EQ(next.weights, weights + 2 * panel_bytes);
        EXPECT_LE(next.step, 64) << "steps " << steps << " tiles " << tiles << " panels " << panels;
        EXPECT_EQ(next.mode(0), kAhead);
        const std::set<int64_t> lines = prefetched_lines(next, tiles, steps);
        for (int64_t line = 0; line < panels * steps; ++line)
          ASSERT_TRUE(lines.count(line)) << "line " << line << " of the next pair is never prefetched: steps "
                                         << steps << " tiles " << tiles << " panels " << panels;
      }
}

// No next pair, fewer than two later tiles, no k steps, or a pair past kMaxPairBytes: no tile prefetches it.
TEST(NextPairPrefetch, NothingWithoutANextPairTwoLaterTilesOrRoomInL2) {
  const std::vector<char> storage(4 * kMaxPairBytes);
  const char* weights = storage.data();
  const int64_t largest = kMaxPairBytes / 2;  // panel bytes of the largest pair that is prefetched
  ASSERT_NE(NextPair(weights, largest, 2, 4, largest / 64).weights, nullptr);
  for (const NextPair& next : {NextPair(weights, 64 * 512, 0, 4, 512), NextPair(weights, 64 * 512, 2, 1, 512),
                               NextPair(weights, 64 * 512, 2, 2, 512), NextPair(weights, 0, 2, 4, 0),
                               NextPair(weights, largest + 64, 2, 4, largest / 64 + 1)}) {
    EXPECT_EQ(next.weights, nullptr);
    EXPECT_EQ(next.mode(0), kAhead);
    for (int64_t ti = 1; ti < 4; ++ti) {
      EXPECT_EQ(next.mode(ti), kNone);
      EXPECT_EQ(next.start(ti), nullptr);
    }
  }
}

TEST(NextPairPrefetch, PanelsOfTheNextPairWithinTheColumnRange) {
  EXPECT_EQ(next_pair_panels(0, 32), 0);   // the last pair
  EXPECT_EQ(next_pair_panels(0, 40), 1);   // a partial panel follows
  EXPECT_EQ(next_pair_panels(0, 48), 1);
  EXPECT_EQ(next_pair_panels(0, 49), 2);
  EXPECT_EQ(next_pair_panels(32, 3072), 2);
  EXPECT_EQ(next_pair_panels(0, 16), 0);   // a single-panel pair at the end
}

}  // namespace
}  // namespace wam::kernels
