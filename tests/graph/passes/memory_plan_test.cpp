// The memory planner: hand cases with known best arenas, the rejections of invalid input, the overlap checker
// catching a broken plan, properties over random graphs for both planners, and a transformer-like workload
// where the greedy planner must come within 5% of the lower bound. Every plan is verified by check_no_overlap().
#include <gtest/gtest.h>

#include <algorithm>
#include <cstdint>
#include <functional>
#include <iostream>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include "base/error.h"
#include "tests/test_util.h"
#include "graph/passes/memory_plan.h"

namespace wam {
namespace {

using testing::throws_with;

constexpr size_t kA = MemoryPlanner::kAlignment;

// Plans and requires a sound plan; the reason and the dump on failure.
::testing::AssertionResult plans_soundly(MemoryPlanner& planner) {
  planner.plan();
  std::string why;
  if (!planner.check_no_overlap(&why))
    return ::testing::AssertionFailure() << why << "\n" << planner.dump();
  if (planner.arena_bytes() < planner.lower_bound_bytes())
    return ::testing::AssertionFailure() << "arena " << planner.arena_bytes() << " is below the lower bound "
                                         << planner.lower_bound_bytes() << "\n" << planner.dump();
  return ::testing::AssertionSuccess();
}

// A planner-independent description of a workload, so both planners see the same buffers.
struct Workload {
  struct Use {
    size_t bytes;
    int first_use, last_use;
  };
  std::vector<Use> buffers;
  std::vector<std::pair<size_t, size_t>> in_place;  // (buffer, input)

  size_t add(size_t bytes, int first_use, int last_use) {
    buffers.push_back({bytes, first_use, last_use});
    return buffers.size() - 1;
  }
  void load(MemoryPlanner& planner) const {
    for (const Use& u : buffers) planner.add_buffer(u.bytes, u.first_use, u.last_use);
    for (const auto& [buffer, input] : in_place) planner.allow_in_place(buffer, input);
  }
};

// Testing-only planners that produce broken plans for the checker to catch.
class AllAtZeroPlanner : public MemoryPlanner {
  std::vector<size_t> place() const override { return std::vector<size_t>(buffers().size(), 0); }
};

// The linear plan with buffer 2 moved onto buffer 1, or moved off the alignment grid.
class CorruptedPlanner : public MemoryPlanner {
 public:
  explicit CorruptedPlanner(bool misalign) : misalign_(misalign) {}

 private:
  std::vector<size_t> place() const override {
    std::vector<size_t> offsets;
    size_t next = 0;
    for (const Buffer& b : buffers()) {
      offsets.push_back(next);
      next += b.bytes;
    }
    offsets[2] = misalign_ ? offsets[2] + 8 : offsets[1];
    return offsets;
  }
  bool misalign_;
};

TEST(MemoryPlan, ChainReusesTheFirstBuffer) {
  // a -> b -> c: c may take a's bytes, since a is dead when c is written.
  Workload w;
  const size_t a = w.add(1000, 0, 1), b = w.add(1000, 1, 2), c = w.add(1000, 2, 3);
  GreedyPlanner greedy;
  w.load(greedy);
  ASSERT_TRUE(plans_soundly(greedy));
  EXPECT_EQ(greedy.offset(a), greedy.offset(c));
  EXPECT_NE(greedy.offset(a), greedy.offset(b));
  EXPECT_EQ(greedy.arena_bytes(), 2 * 1024u);
  EXPECT_EQ(greedy.lower_bound_bytes(), 2 * 1024u);

  LinearPlanner linear;
  w.load(linear);
  ASSERT_TRUE(plans_soundly(linear));
  EXPECT_EQ(linear.arena_bytes(), 3 * 1024u);
  EXPECT_EQ(linear.arena_bytes(), linear.naive_bytes());
}

TEST(MemoryPlan, TwoLongLivedBuffersKeepApartAndTemporariesShareTheRest) {
  Workload w;
  const size_t long1 = w.add(4096, 0, 9), long2 = w.add(4096, 0, 9);
  for (int step = 0; step < 9; ++step) w.add(1024, step, step + 1);
  GreedyPlanner greedy;
  w.load(greedy);
  ASSERT_TRUE(plans_soundly(greedy));
  EXPECT_NE(greedy.offset(long1), greedy.offset(long2));
  EXPECT_EQ(greedy.lower_bound_bytes(), 8192u + 2048u);
  EXPECT_EQ(greedy.arena_bytes(), greedy.lower_bound_bytes());
  EXPECT_EQ(greedy.naive_bytes(), 8192u + 9 * 1024u);
}

// By size alone: a (4 units, step 1) at 0, the long-lived b (3, steps 0..3) above it at 4, d (3, steps 2..3)
// back at 0, and c (2, steps 2..3) finds only the unit between d and b too small: above b, 9 units. The lower bound is 8
// (b + c + d at steps 2..3), which the planner reaches with the long-lived b placed first (GreedyPlanner's tiers).
TEST(MemoryPlan, LongLivedBuffersFirstWhenSizeOrderFragments) {
  Workload w;
  const size_t a = w.add(4 * kA, 1, 1), b = w.add(3 * kA, 0, 3), c = w.add(2 * kA, 2, 3), d = w.add(3 * kA, 2, 3);
  GreedyPlanner greedy;
  w.load(greedy);
  ASSERT_TRUE(plans_soundly(greedy));
  EXPECT_EQ(greedy.lower_bound_bytes(), 8 * kA);
  EXPECT_EQ(greedy.arena_bytes(), 8 * kA) << greedy.dump();
  EXPECT_EQ(greedy.offset(b), 0u);
  EXPECT_EQ(greedy.offset(a), 3 * kA);
  EXPECT_EQ(greedy.offset(d), 3 * kA);  // the tier order: b, then by size a, d, c
  EXPECT_EQ(greedy.offset(c), 6 * kA);
}

TEST(MemoryPlan, InPlaceAddSharesTheOffset) {
  // y = x + other at step 1, where x dies: y may be written over x.
  Workload w;
  const size_t x = w.add(4096, 0, 1), other = w.add(4096, 0, 2), y = w.add(4096, 1, 3);
  w.in_place.push_back({y, x});
  GreedyPlanner greedy;
  w.load(greedy);
  ASSERT_TRUE(plans_soundly(greedy));
  EXPECT_EQ(greedy.offset(y), greedy.offset(x));
  EXPECT_NE(greedy.offset(other), greedy.offset(x));
  EXPECT_EQ(greedy.lower_bound_bytes(), 8192u);  // x and y count once at their handoff
  EXPECT_EQ(greedy.arena_bytes(), 8192u);

  // Near miss: without the permission, the same buffers must not share.
  Workload apart = w;
  apart.in_place.clear();
  GreedyPlanner separate;
  apart.load(separate);
  ASSERT_TRUE(plans_soundly(separate));
  EXPECT_NE(separate.offset(y), separate.offset(x));
  EXPECT_EQ(separate.lower_bound_bytes(), 3 * 4096u);
  EXPECT_EQ(separate.arena_bytes(), 3 * 4096u);
}

TEST(MemoryPlan, InPlaceChainOfDifferentSizesPacksLikeItsMembers) {
  // A large input handed to a small long-lived output: the chain must not reserve the large size for all of its
  // lifetime, so `late` (live only after the handoff) fits beside the small output.
  Workload w;
  const size_t big = w.add(8192, 0, 2), small = w.add(1024, 2, 9), late = w.add(7168, 4, 9);
  w.in_place.push_back({small, big});
  GreedyPlanner greedy;
  w.load(greedy);
  ASSERT_TRUE(plans_soundly(greedy));
  EXPECT_EQ(greedy.offset(small), greedy.offset(big));
  EXPECT_NE(greedy.offset(late), greedy.offset(small));
  EXPECT_EQ(greedy.lower_bound_bytes(), 8192u);
  EXPECT_EQ(greedy.arena_bytes(), 8192u);
}

TEST(MemoryPlan, ZeroByteBuffersTakeNoSpace) {
  GreedyPlanner only_empty;
  only_empty.add_buffer(0, 0, 5);
  only_empty.add_buffer(0, 2, 3);
  ASSERT_TRUE(plans_soundly(only_empty));
  EXPECT_EQ(only_empty.arena_bytes(), 0u);
  EXPECT_EQ(only_empty.lower_bound_bytes(), 0u);
  EXPECT_EQ(only_empty.naive_bytes(), 0u);

  Workload w;
  w.add(0, 0, 9);
  const size_t a = w.add(60, 0, 3);
  const size_t empty_over_a = w.add(0, 3, 4);
  w.add(60, 1, 5);
  w.in_place.push_back({empty_over_a, a});
  GreedyPlanner greedy;
  LinearPlanner linear;
  for (MemoryPlanner* planner : {static_cast<MemoryPlanner*>(&greedy), static_cast<MemoryPlanner*>(&linear)}) {
    w.load(*planner);
    EXPECT_TRUE(plans_soundly(*planner));
    EXPECT_EQ(planner->arena_bytes(), 2 * kA);
    EXPECT_EQ(planner->lower_bound_bytes(), 2 * kA);
  }
  GreedyPlanner none;
  ASSERT_TRUE(plans_soundly(none));
  EXPECT_EQ(none.arena_bytes(), 0u);
}

TEST(MemoryPlan, SizesAndOffsetsAreAligned) {
  GreedyPlanner planner;
  planner.add_buffer(1, 0, 2);
  planner.add_buffer(65, 1, 3);
  planner.add_buffer(64, 2, 2);
  EXPECT_EQ(planner.naive_bytes(), kA + 2 * kA + kA);
  ASSERT_TRUE(plans_soundly(planner));
  for (size_t id = 0; id < planner.buffer_count(); ++id) EXPECT_EQ(planner.offset(id) % kA, 0u) << id;
}

TEST(MemoryPlan, RejectsInvalidInput) {
  GreedyPlanner planner;
  EXPECT_TRUE(throws_with([&] { planner.add_buffer(64, 5, 4); }, {"buffer 0", "last_use 4", "first_use 5"}));
  EXPECT_TRUE(throws_with([&] { planner.add_buffer(64, -1, 4); }, {"buffer 0", "negative"}));
  const size_t a = planner.add_buffer(64, 0, 2), b = planner.add_buffer(64, 2, 4), c = planner.add_buffer(64, 3, 4);
  EXPECT_TRUE(throws_with([&] { planner.allow_in_place(b, 7); }, {"allow_in_place(1, 7)", "unknown buffer id 7"}));
  EXPECT_TRUE(throws_with([&] { planner.allow_in_place(9, a); }, {"unknown buffer id 9", "3 buffers"}));
  EXPECT_TRUE(throws_with([&] { planner.allow_in_place(c, a); },
                          {"allow_in_place(2, 0)", "last used at step 2", "first used at step 3", "hand off"}));
  EXPECT_TRUE(throws_with([&] { planner.allow_in_place(a, a); }, {"itself"}));
  EXPECT_TRUE(throws_with([&] { planner.offset(a); }, {"offset(0)", "plan() has not run"}));
  EXPECT_TRUE(throws_with([&] { planner.arena_bytes(); }, {"plan() has not run"}));
  EXPECT_TRUE(throws_with([&] { planner.offset(3); }, {"offset()", "unknown buffer id 3"}));

  planner.allow_in_place(b, a);
  planner.allow_in_place(b, a);  // the same pair again is harmless
  const size_t d = planner.add_buffer(64, 2, 3);
  EXPECT_TRUE(throws_with([&] { planner.allow_in_place(d, a); }, {"input 0 is already overwritten by buffer 1"}));
  const size_t e = planner.add_buffer(64, 0, 2);
  EXPECT_TRUE(throws_with([&] { planner.allow_in_place(b, e); }, {"buffer 1 is already written over buffer 0"}));

  // Adding after a plan drops the plan until the next plan().
  ASSERT_TRUE(plans_soundly(planner));
  planner.add_buffer(64, 0, 1);
  EXPECT_TRUE(throws_with([&] { planner.arena_bytes(); }, {"plan() has not run since the last change"}));

  // A cycle needs buffers live at the handoff step alone.
  GreedyPlanner loop;
  const size_t p = loop.add_buffer(64, 3, 3), q = loop.add_buffer(64, 3, 3);
  loop.allow_in_place(q, p);
  EXPECT_TRUE(throws_with([&] { loop.allow_in_place(p, q); }, {"cycle"}));
}

TEST(MemoryPlan, CheckerCatchesOverlaps) {
  Workload w;
  w.add(256, 0, 3);
  w.add(256, 1, 4);
  w.add(256, 2, 5);
  w.add(0, 0, 5);

  AllAtZeroPlanner at_zero;
  w.load(at_zero);
  at_zero.plan();
  std::string why;
  EXPECT_FALSE(at_zero.check_no_overlap(&why));
  EXPECT_NE(why.find("buffer 0 (steps 0..3, bytes [0, 256))"), std::string::npos) << why;
  EXPECT_NE(why.find("buffer 1 (steps 1..4, bytes [0, 256))"), std::string::npos) << why;
  EXPECT_NE(why.find("live at step 1"), std::string::npos) << why;
  EXPECT_FALSE(at_zero.check_no_overlap());  // without a reason as well

  CorruptedPlanner moved(false);
  w.load(moved);
  moved.plan();
  EXPECT_FALSE(moved.check_no_overlap(&why));
  EXPECT_NE(why.find("buffer 1"), std::string::npos) << why;
  EXPECT_NE(why.find("buffer 2"), std::string::npos) << why;

  CorruptedPlanner misaligned(true);
  w.load(misaligned);
  misaligned.plan();
  EXPECT_FALSE(misaligned.check_no_overlap(&why));
  EXPECT_NE(why.find("buffer 2 has offset 520, not a multiple of 64"), std::string::npos) << why;

  GreedyPlanner unplanned;
  w.load(unplanned);
  EXPECT_FALSE(unplanned.check_no_overlap(&why));
  EXPECT_NE(why.find("plan() has not run"), std::string::npos) << why;
}

TEST(MemoryPlan, CheckerExemptsOnlyTheInPlacePair) {
  // All at zero is sound for an in-place pair alone, and unsound once a third buffer shares its steps.
  AllAtZeroPlanner pair;
  const size_t x = pair.add_buffer(128, 0, 1), y = pair.add_buffer(128, 1, 2);
  pair.allow_in_place(y, x);
  pair.plan();
  std::string why;
  EXPECT_TRUE(pair.check_no_overlap(&why)) << why;
  pair.add_buffer(64, 1, 1);
  pair.plan();
  EXPECT_FALSE(pair.check_no_overlap(&why));
  EXPECT_NE(why.find("buffer 2"), std::string::npos) << why;
}

TEST(MemoryPlan, DumpShowsTheTableAndTimeline) {
  GreedyPlanner planner;
  const size_t x = planner.add_buffer(500, 0, 1);
  planner.add_buffer(4096, 0, 3);
  const size_t y = planner.add_buffer(500, 1, 3);
  planner.allow_in_place(y, x);
  EXPECT_NE(planner.dump().find("(not planned)"), std::string::npos);
  planner.plan();
  const std::string text = planner.dump();
  EXPECT_NE(text.find("3 buffers over steps 0..3; arena 4.50 KiB, lower bound 4.50 KiB, naive 5.00 KiB"),
            std::string::npos) << text;
  EXPECT_NE(text.find("    id        bytes         steps       offset in-place  timeline (one column = 1 step)"),
            std::string::npos) << text;
  EXPECT_NE(text.find("     0          512          0..1         4096        -  ##.."), std::string::npos) << text;
  EXPECT_NE(text.find("     1         4096          0..3            0        -  ####"), std::string::npos) << text;
  EXPECT_NE(text.find("     2          512          1..3         4096   over 0  .###"), std::string::npos) << text;

  // A long schedule folds several steps into one column, at most 100 columns.
  LinearPlanner long_run;
  long_run.add_buffer(64, 0, 299);
  long_run.add_buffer(64, 150, 155);
  long_run.plan();
  const std::string folded = long_run.dump();
  EXPECT_NE(folded.find("(one column = 3 steps)"), std::string::npos) << folded;
  EXPECT_NE(folded.find("  " + std::string(100, '#') + "\n"), std::string::npos) << folded;
  EXPECT_NE(folded.find("  " + std::string(50, '.') + "##" + std::string(48, '.') + "\n"), std::string::npos)
      << folded;
}

// A random schedule: 50..300 steps, one or two outputs a step of 0..1 MiB, mostly short lifetimes with some
// long ones, and ~30% of the steps writing their output over an input that dies there.
Workload random_workload(uint64_t seed) {
  std::mt19937_64 rng(seed);
  const auto uniform = [&](int64_t lo, int64_t hi) { return std::uniform_int_distribution<int64_t>(lo, hi)(rng); };
  const int steps = static_cast<int>(uniform(50, 300));
  Workload w;
  std::vector<std::vector<size_t>> dying_at(steps);  // buffers by last use, not yet overwritten
  for (int step = 0; step < steps; ++step) {
    const int outputs = uniform(0, 3) == 0 ? 2 : 1;
    for (int k = 0; k < outputs; ++k) {
      const size_t bytes = uniform(0, 19) == 0 ? 0 : static_cast<size_t>(uniform(1, 1 << 20));
      const int64_t kind = uniform(0, 19);
      const int64_t length = kind < 14 ? uniform(0, 4) : kind < 19 ? uniform(5, 30) : uniform(30, steps);
      const int last = static_cast<int>(std::min<int64_t>(step + length, steps - 1));
      const size_t id = w.add(bytes, step, last);
      if (k == 0 && !dying_at[step].empty() && uniform(0, 9) < 3) {
        const size_t pick = static_cast<size_t>(uniform(0, static_cast<int64_t>(dying_at[step].size()) - 1));
        w.in_place.push_back({id, dying_at[step][pick]});
        dying_at[step].erase(dying_at[step].begin() + static_cast<std::ptrdiff_t>(pick));
      }
      if (last > step) dying_at[last].push_back(id);
    }
  }
  return w;
}

TEST(MemoryPlan, RandomGraphsPlanSoundlyWithinBounds) {
  constexpr int kGraphs = 500;
  double worst = 0, total = 0;
  uint64_t worst_seed = 0;
  size_t buffers = 0, pairs = 0;
  for (int g = 0; g < kGraphs; ++g) {
    const uint64_t seed = 1000 + static_cast<uint64_t>(g);
    const Workload w = random_workload(seed);
    buffers += w.buffers.size();
    pairs += w.in_place.size();

    LinearPlanner linear;
    w.load(linear);
    ASSERT_TRUE(plans_soundly(linear)) << "seed " << seed;
    ASSERT_EQ(linear.arena_bytes(), linear.naive_bytes()) << "seed " << seed;

    GreedyPlanner greedy;
    w.load(greedy);
    ASSERT_TRUE(plans_soundly(greedy)) << "seed " << seed;
    ASSERT_LE(greedy.arena_bytes(), greedy.naive_bytes()) << "seed " << seed;
    ASSERT_EQ(greedy.lower_bound_bytes(), linear.lower_bound_bytes()) << "seed " << seed;
    ASSERT_GT(greedy.lower_bound_bytes(), 0u) << "seed " << seed;

    const double ratio = static_cast<double>(greedy.arena_bytes()) / static_cast<double>(greedy.lower_bound_bytes());
    total += ratio;
    if (ratio > worst) {
      worst = ratio;
      worst_seed = seed;
    }
  }
  const double mean = total / kGraphs;
  std::cout << "[ memory  ] " << kGraphs << " random graphs (" << buffers << " buffers, " << pairs
            << " in-place pairs): greedy/lower-bound mean " << mean << ", worst " << worst << " (seed " << worst_seed
            << ")\n";
  RecordProperty("greedy_over_lower_bound_mean", std::to_string(mean));
  RecordProperty("greedy_over_lower_bound_worst", std::to_string(worst));
}

// A decoder-style schedule: a residual stream live throughout and, per layer, norm -> q, k, v -> scores ->
// softmax (in place) -> attention -> projection -> add into the residual, then norm -> FFN up -> GELU (in place)
// -> FFN down -> add into the residual; a final norm and output head.
Workload transformer_workload(int layers) {
  constexpr size_t kSeq = 384, kModel = 1024, kHeads = 16, kFfn = 4 * kModel, kOut = 2048, kF32 = 4;
  constexpr size_t kActivation = kSeq * kModel * kF32;
  constexpr int kStepsPerLayer = 14;
  const int steps = layers * kStepsPerLayer + 3;
  Workload w;
  w.add(kActivation, 0, steps - 1);  // the residual stream
  for (int layer = 0; layer < layers; ++layer) {
    const int t = layer * kStepsPerLayer;
    w.add(kActivation, t, t + 3);                                            // norm
    w.add(kActivation, t + 1, t + 4);                                        // q
    w.add(kActivation, t + 2, t + 4);                                        // k
    w.add(kActivation, t + 3, t + 6);                                        // v
    const size_t scores = w.add(kHeads * kSeq * kSeq * kF32, t + 4, t + 5);  // q k^T
    const size_t probs = w.add(kHeads * kSeq * kSeq * kF32, t + 5, t + 6);   // softmax
    w.in_place.push_back({probs, scores});
    w.add(kActivation, t + 6, t + 7);                   // probs v
    w.add(kActivation, t + 7, t + 8);                   // output projection; step t + 8 adds it into the stream
    w.add(kActivation, t + 9, t + 10);                  // norm
    const size_t up = w.add(kSeq * kFfn * kF32, t + 10, t + 11);
    const size_t gelu = w.add(kSeq * kFfn * kF32, t + 11, t + 12);
    w.in_place.push_back({gelu, up});
    w.add(kActivation, t + 12, t + 13);  // FFN down; step t + 13 adds it into the stream
  }
  const int t = layers * kStepsPerLayer;
  w.add(kActivation, t, t + 1);           // final norm
  w.add(kSeq * kOut * kF32, t + 1, t + 2);  // head
  return w;
}

TEST(MemoryPlan, TransformerLikeWorkloadIsNearTheLowerBound) {
  const Workload w = transformer_workload(30);
  GreedyPlanner greedy;
  w.load(greedy);
  ASSERT_TRUE(plans_soundly(greedy));
  LinearPlanner linear;
  w.load(linear);
  ASSERT_TRUE(plans_soundly(linear));

  const double ratio = static_cast<double>(greedy.arena_bytes()) / static_cast<double>(greedy.lower_bound_bytes());
  std::cout << "[ memory  ] transformer, 30 layers, " << greedy.buffer_count() << " buffers: greedy arena "
            << greedy.arena_bytes() << " B, lower bound " << greedy.lower_bound_bytes() << " B (ratio " << ratio
            << "), naive " << greedy.naive_bytes() << " B\n";
  RecordProperty("transformer_greedy_over_lower_bound", std::to_string(ratio));
  EXPECT_LE(ratio, 1.05);
  EXPECT_EQ(linear.arena_bytes(), linear.naive_bytes());
}

}  // namespace
}  // namespace wam
