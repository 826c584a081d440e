// GateMetric::evaluate does not touch the heap once its scratch exists for a horizon, arm layout and frame
// size: the policy calls it on every step. Proved by counting calls of the global operator new (this binary
// replaces it). OpenCV allocates matrix data with its own fastMalloc, but every cv::Mat allocation also
// creates its UMatData with operator new, so a reallocated scratch matrix is counted too.
#include <gtest/gtest.h>

#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <new>
#include <vector>

#include "runtime/gate.h"

#include "tests/allocation_counter.h"

namespace wam {
namespace {

TEST(GateAllocation, RepeatedEvaluationsAllocateNothing) {
#ifdef WAM_SANITIZER_BUILD
  GTEST_SKIP() << "a sanitizer build keeps its own operator new: allocations are counted in the plain build";
#endif
  GateStats stats;
  for (int i = 0; i < 256; ++i) {
    stats.coordination.push_back(2.0 * i / 256.0);
    stats.visual.push_back(2.0 * i / 256.0);
    stats.combined.push_back(i / 256.0);
  }
  stats.arms = robotwin_gate_arms();
  const int64_t horizon = 32, action_dim = 14, height = 37, width = 53;
  std::vector<float> probe(size_t(horizon * action_dim));
  std::vector<uint8_t> frames(size_t(3 * height * width * 3));
  auto vary = [&](int call) {  // new values each call, same sizes
    for (size_t i = 0; i < probe.size(); ++i) probe[i] = float((i * 7 + size_t(call) * 13) % 29) * 0.1f;
    for (size_t i = 0; i < frames.size(); ++i) frames[i] = uint8_t((i * 31 + size_t(call) * 17) % 251);
  };

  GateMetric gate;
  vary(0);
  long before = testing::allocation_count();
  const GateDecision first = gate.evaluate(probe.data(), horizon, action_dim, frames.data(), height, width, stats);
  // The first call builds the scratch: this also shows that the counter sees the allocations it must.
  EXPECT_GT(testing::allocation_count() - before, 0);
  EXPECT_GE(first.budget, 1);

  before = testing::allocation_count();
  int budgets = 0;
  for (int call = 1; call <= 20; ++call) {
    vary(call);
    budgets += gate.evaluate(probe.data(), horizon, action_dim, frames.data(), height, width, stats).budget;
  }
  EXPECT_EQ(testing::allocation_count() - before, 0);
  EXPECT_GE(budgets, 20);

  // A new frame size reallocates the difference image once, then is steady again.
  const int64_t h2 = 24, w2 = 40;
  std::vector<uint8_t> small(size_t(3 * h2 * w2 * 3), 7);
  before = testing::allocation_count();
  gate.evaluate(probe.data(), horizon, action_dim, small.data(), h2, w2, stats);
  EXPECT_GT(testing::allocation_count() - before, 0);
  before = testing::allocation_count();
  for (int call = 0; call < 5; ++call) gate.evaluate(probe.data(), horizon, action_dim, small.data(), h2, w2, stats);
  EXPECT_EQ(testing::allocation_count() - before, 0);
}

}  // namespace
}  // namespace wam
