#include "engine/thread_pool.h"

#include <gtest/gtest.h>
#include <time.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <functional>
#include <future>
#include <new>
#include <set>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

#include "base/error.h"

#include "tests/allocation_counter.h"

namespace wam {
namespace {

using Range = ThreadPool::Range;

const std::vector<int> kThreadCounts = {1, 2, 3, 4, 5, 8, 16};
const std::vector<int64_t> kCounts = {0, 1, 2, 3, 4, 5, 7, 8, 15, 16, 17, 31, 33, 100, 1000, 4097};

// Runs `fn` on another thread; if it does not finish within `seconds`, the test fails and the binary exits
// (a hung pool must fail the run, not hang it).
template <class F>
void run_with_timeout(const char* what, double seconds, F fn) {
  auto future = std::async(std::launch::async, std::move(fn));
  if (future.wait_for(std::chrono::duration<double>(seconds)) != std::future_status::ready) {
    ADD_FAILURE() << what << ": did not finish within " << seconds << " s (deadlock?)";
    std::fprintf(stderr, "FATAL: %s timed out after %.0f s; exiting instead of hanging\n", what, seconds);
    std::fflush(stderr);
    std::_Exit(1);
  }
  future.get();  // rethrows a failure from inside
}

// The documented formula, written out independently of the implementation.
Range expected_chunk(int64_t n, int T, int t) {
  const int64_t q = n / T, r = n % T;
  const int64_t b = t * q + std::min<int64_t>(t, r);
  const int64_t e = (t + 1) * q + std::min<int64_t>(t + 1, r);
  return {b, e};
}
Range expected_aligned_chunk(int64_t n, int64_t g, int T, int t) {
  const int64_t units = (n + g - 1) / g;
  const Range u = expected_chunk(units, T, t);
  return {std::min(u.begin * g, n), std::min(u.end * g, n)};
}

// Records every chunk a call produced, indexed by `thread`.
struct ChunkLog {
  explicit ChunkLog(int threads) : ranges(threads), calls(threads) {
    for (auto& c : calls) c.store(0);
  }
  std::vector<Range> ranges;
  std::vector<std::atomic<int>> calls;
};

double thread_cpu_seconds() {
  timespec ts{};
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return static_cast<double>(ts.tv_sec) + 1e-9 * static_cast<double>(ts.tv_nsec);
}
double process_cpu_seconds() {
  timespec ts{};
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &ts);
  return static_cast<double>(ts.tv_sec) + 1e-9 * static_cast<double>(ts.tv_nsec);
}

TEST(ThreadPoolTest, RejectsNonPositiveThreadCounts) {
  EXPECT_THROW(ThreadPool(0), Error);
  EXPECT_THROW(ThreadPool(-3), Error);
  try {
    ThreadPool pool(0);
    FAIL();
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("threads"), std::string::npos) << e.what();
  }
}

TEST(ThreadPoolTest, ThreadsAndDefaultThreads) {
  ThreadPool pool(3);
  EXPECT_EQ(pool.threads(), 3);
  EXPECT_GE(ThreadPool::default_threads(), 1);
  const unsigned hw = std::thread::hardware_concurrency();
  if (hw > 0) {
    EXPECT_EQ(ThreadPool::default_threads(), static_cast<int>(hw));
  }
}

TEST(ThreadPoolTest, RejectsBadArguments) {
  ThreadPool pool(2);
  EXPECT_THROW(pool.parallel_for(-1, [](int64_t, int64_t, int) {}), Error);
  EXPECT_THROW(pool.parallel_for_aligned(10, 0, [](int64_t, int64_t, int) {}), Error);
}

TEST(ThreadPoolTest, EveryIndexVisitedExactlyOnce) {
  for (int T : kThreadCounts) {
    ThreadPool pool(T);
    for (int64_t n : kCounts) {
      for (int64_t grain : {int64_t{0}, int64_t{1}, int64_t{3}, int64_t{16}}) {  // 0 = plain parallel_for
        std::vector<std::atomic<int>> visits(static_cast<size_t>(n));
        for (auto& v : visits) v.store(0);
        std::atomic<int> bad_calls{0};
        auto body = [&](int64_t b, int64_t e, int t) {
          if (b >= e || b < 0 || e > n || t < 0 || t >= T) bad_calls.fetch_add(1);
          for (int64_t i = b; i < e && i >= 0 && i < n; ++i) visits[static_cast<size_t>(i)].fetch_add(1);
        };
        if (grain == 0) {
          pool.parallel_for(n, body);
        } else {
          pool.parallel_for_aligned(n, grain, body);
        }
        EXPECT_EQ(bad_calls.load(), 0) << "T=" << T << " n=" << n << " grain=" << grain;
        for (int64_t i = 0; i < n; ++i) {
          ASSERT_EQ(visits[static_cast<size_t>(i)].load(), 1) << "T=" << T << " n=" << n << " grain=" << grain
                                                              << " i=" << i;
        }
      }
    }
  }
}

TEST(ThreadPoolTest, ChunkBoundariesFollowTheDocumentedFormula) {
  for (int T : kThreadCounts) {
    ThreadPool pool(T);
    for (int64_t n : kCounts) {
      for (int repeat = 0; repeat < 3; ++repeat) {
        ChunkLog log(T);
        pool.parallel_for(n, [&](int64_t b, int64_t e, int t) {
          log.ranges[static_cast<size_t>(t)] = {b, e};
          log.calls[static_cast<size_t>(t)].fetch_add(1);
        });
        for (int t = 0; t < T; ++t) {
          const Range want = expected_chunk(n, T, t);
          EXPECT_EQ(ThreadPool::chunk_range(n, T, t), want) << "T=" << T << " n=" << n << " t=" << t;
          const bool nonempty = want.begin < want.end;
          EXPECT_EQ(log.calls[static_cast<size_t>(t)].load(), nonempty ? 1 : 0) << "T=" << T << " n=" << n;
          if (nonempty) {
            EXPECT_EQ(log.ranges[static_cast<size_t>(t)], want) << "T=" << T << " n=" << n << " t=" << t;
          }
        }
      }
    }
  }
  // Spot values of the formula: 10 items over 4 threads -> 3,3,2,2.
  EXPECT_EQ(ThreadPool::chunk_range(10, 4, 0), (Range{0, 3}));
  EXPECT_EQ(ThreadPool::chunk_range(10, 4, 1), (Range{3, 6}));
  EXPECT_EQ(ThreadPool::chunk_range(10, 4, 2), (Range{6, 8}));
  EXPECT_EQ(ThreadPool::chunk_range(10, 4, 3), (Range{8, 10}));
  // Huge counts do not overflow.
  const int64_t big = INT64_MAX;
  EXPECT_EQ(ThreadPool::chunk_range(big, 3, 2).end, big);
  EXPECT_EQ(ThreadPool::aligned_chunk_range(big, 16, 3, 2).end, big);
  EXPECT_EQ(ThreadPool::aligned_chunk_range(big, 16, 3, 1).end % 16, 0);
}

TEST(ThreadPoolTest, AlignedBoundariesAreMultiplesOfGrainAndBalanced) {
  for (int T : kThreadCounts) {
    ThreadPool pool(T);
    for (int64_t n : {int64_t{0}, int64_t{1}, int64_t{15}, int64_t{16}, int64_t{17}, int64_t{64}, int64_t{100},
                      int64_t{1000}, int64_t{4096}, int64_t{4100}}) {
      for (int64_t g : {int64_t{1}, int64_t{4}, int64_t{16}, int64_t{48}}) {
        ChunkLog log(T);
        pool.parallel_for_aligned(n, g, [&](int64_t b, int64_t e, int t) {
          log.ranges[static_cast<size_t>(t)] = {b, e};
          log.calls[static_cast<size_t>(t)].fetch_add(1);
        });
        int64_t covered = 0, min_units = INT64_MAX, max_units = 0;
        for (int t = 0; t < T; ++t) {
          const Range want = expected_aligned_chunk(n, g, T, t);
          EXPECT_EQ(ThreadPool::aligned_chunk_range(n, g, T, t), want);
          EXPECT_TRUE(want.begin == n || want.begin % g == 0) << "T=" << T << " n=" << n << " g=" << g << " t=" << t;
          EXPECT_TRUE(want.end == n || want.end % g == 0) << "T=" << T << " n=" << n << " g=" << g << " t=" << t;
          EXPECT_EQ(want.begin, covered);
          covered = want.end;
          const bool nonempty = want.begin < want.end;
          EXPECT_EQ(log.calls[static_cast<size_t>(t)].load(), nonempty ? 1 : 0);
          if (nonempty) {
            EXPECT_EQ(log.ranges[static_cast<size_t>(t)], want);
            const int64_t units = (want.end - want.begin + g - 1) / g;
            min_units = std::min(min_units, units);
            max_units = std::max(max_units, units);
          }
        }
        EXPECT_EQ(covered, n);
        if (n > 0) {  // balanced: chunk sizes in units differ by at most one
          EXPECT_LE(max_units - min_units, 1) << "T=" << T << " n=" << n << " g=" << g;
        }
      }
    }
  }
  // GEMM panels: 100 columns in panels of 16 over 3 threads -> units 7 -> 3,2,2 panels -> [0,48) [48,80) [80,100).
  EXPECT_EQ(ThreadPool::aligned_chunk_range(100, 16, 3, 0), (Range{0, 48}));
  EXPECT_EQ(ThreadPool::aligned_chunk_range(100, 16, 3, 1), (Range{48, 80}));
  EXPECT_EQ(ThreadPool::aligned_chunk_range(100, 16, 3, 2), (Range{80, 100}));
}

TEST(ThreadPoolTest, ChunkZeroOnCallerOthersOnDistinctWorkers) {
  const int T = 4;
  ThreadPool pool(T);
  std::vector<std::thread::id> ids(T);
  std::atomic<int> started{0};
  pool.parallel_for(T * 10, [&](int64_t, int64_t, int t) {
    ids[static_cast<size_t>(t)] = std::this_thread::get_id();
    if (t != 0) {
      started.fetch_add(1);
      return;
    }
    // Hold chunk 0 until every worker has taken its chunk, so the caller steals none of them.
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::seconds(30);
    while (started.load() < T - 1 && std::chrono::steady_clock::now() < deadline) std::this_thread::yield();
  });
  EXPECT_EQ(started.load(), T - 1);
  EXPECT_EQ(ids[0], std::this_thread::get_id());
  std::set<std::thread::id> distinct(ids.begin(), ids.end());
  EXPECT_EQ(distinct.size(), static_cast<size_t>(T));
}

TEST(ThreadPoolTest, CallerTakesChunksOfSleepingWorkersCorrectly) {
  // Workers asleep before every call: the caller often runs their chunks itself. Whoever runs a chunk, each runs
  // exactly once with the documented boundaries and its own index.
  const int T = 3;
  ThreadPool pool(T);
  int on_caller = 0;
  for (int call = 0; call < 100; ++call) {
    std::this_thread::sleep_for(std::chrono::microseconds(200));
    ChunkLog log(T);
    std::vector<std::thread::id> ids(T);
    pool.parallel_for(30, [&](int64_t b, int64_t e, int t) {
      log.ranges[static_cast<size_t>(t)] = {b, e};
      log.calls[static_cast<size_t>(t)].fetch_add(1);
      ids[static_cast<size_t>(t)] = std::this_thread::get_id();
    });
    for (int t = 0; t < T; ++t) {
      ASSERT_EQ(log.calls[static_cast<size_t>(t)].load(), 1);
      ASSERT_EQ(log.ranges[static_cast<size_t>(t)], ThreadPool::chunk_range(30, T, t));
      if (t > 0 && ids[static_cast<size_t>(t)] == std::this_thread::get_id()) ++on_caller;
    }
  }
  std::printf("  chunks 1..%d run by the caller: %d of %d\n", T - 1, on_caller, 100 * (T - 1));
}

std::atomic<int64_t> g_function_sum{0};
void add_range(int64_t b, int64_t e, int) {
  for (int64_t i = b; i < e; ++i) g_function_sum.fetch_add(i);
}
struct ConstSummer {
  std::atomic<int64_t>* sum;
  void operator()(int64_t b, int64_t e, int) const {
    for (int64_t i = b; i < e; ++i) sum->fetch_add(i);
  }
};

TEST(ThreadPoolTest, AcceptsAnyCallable) {
  ThreadPool pool(3);
  pool.parallel_for(100, add_range);   // function
  pool.parallel_for(100, &add_range);  // function pointer
  const std::function<void(int64_t, int64_t, int)> f = add_range;
  pool.parallel_for(100, f);  // std::function
  std::atomic<int64_t> sum{0};
  const ConstSummer summer{&sum};
  pool.parallel_for_aligned(100, 16, summer);  // const functor
  EXPECT_EQ(g_function_sum.load(), 3 * 4950);
  EXPECT_EQ(sum.load(), 4950);
}

TEST(ThreadPoolTest, OneThreadPoolRunsInline) {
  ThreadPool pool(1);
  EXPECT_EQ(pool.threads(), 1);
  int calls = 0;
  std::thread::id where;
  pool.parallel_for(1000, [&](int64_t b, int64_t e, int t) {  // plain int: would race if not inline
    ++calls;
    where = std::this_thread::get_id();
    EXPECT_EQ(b, 0);
    EXPECT_EQ(e, 1000);
    EXPECT_EQ(t, 0);
  });
  EXPECT_EQ(calls, 1);
  EXPECT_EQ(where, std::this_thread::get_id());
}

TEST(ThreadPoolTest, ExceptionsPropagateToTheCaller) {
  ThreadPool pool(4);
  for (int thrower = 0; thrower < 4; ++thrower) {
    try {
      pool.parallel_for(400, [&](int64_t, int64_t, int t) {
        if (t == thrower) fail("chunk ", t, " failed");
      });
      FAIL() << "no exception";
    } catch (const Error& e) {
      EXPECT_EQ(std::string(e.what()), cat("chunk ", thrower, " failed"));
    }
  }
  // Several throwers: exactly one exception arrives, of one of the thrown types.
  std::atomic<int> finished{0};
  EXPECT_THROW(pool.parallel_for(400,
                                 [&](int64_t, int64_t, int t) {
                                   finished.fetch_add(1);
                                   if (t % 2 == 0) throw std::runtime_error("even");
                                   throw std::logic_error("odd");
                                 }),
               std::exception);
  EXPECT_EQ(finished.load(), 4);  // every chunk ran to its end before the caller resumed
  // Non-std exception types survive too, and the pool remains usable.
  EXPECT_THROW(pool.parallel_for(8, [](int64_t, int64_t, int t) {
    if (t == 3) throw 42;
  }),
               int);
  std::atomic<int64_t> sum{0};
  pool.parallel_for(100, [&](int64_t b, int64_t e, int) {
    for (int64_t i = b; i < e; ++i) sum.fetch_add(i);
  });
  EXPECT_EQ(sum.load(), 4950);
  // Inline path (1 thread) propagates as well.
  ThreadPool one(1);
  EXPECT_THROW(one.parallel_for(5, [](int64_t, int64_t, int) { fail("inline"); }), Error);
}

TEST(ThreadPoolTest, NestedCallsRunInlineWithoutDeadlock) {
  run_with_timeout("nested parallel_for", 60, [] {
    ThreadPool pool(4);
    const int64_t outer = 8, inner = 50;
    std::vector<std::atomic<int>> visits(static_cast<size_t>(outer * inner));
    for (auto& v : visits) v.store(0);
    std::atomic<int> wrong_thread{0}, bad_inner_index{0};
    pool.parallel_for(outer, [&](int64_t ob, int64_t oe, int) {
      const auto me = std::this_thread::get_id();
      for (int64_t o = ob; o < oe; ++o) {
        std::vector<Range> seen(4);
        pool.parallel_for(inner, [&](int64_t ib, int64_t ie, int it) {
          if (std::this_thread::get_id() != me) wrong_thread.fetch_add(1);
          if (it < 0 || it >= 4) {
            bad_inner_index.fetch_add(1);
            return;
          }
          seen[static_cast<size_t>(it)] = {ib, ie};
          for (int64_t i = ib; i < ie; ++i) visits[static_cast<size_t>(o * inner + i)].fetch_add(1);
          // Doubly nested, and aligned.
          pool.parallel_for_aligned(32, 16, [&](int64_t, int64_t, int) {
            if (std::this_thread::get_id() != me) wrong_thread.fetch_add(1);
          });
        });
        for (int t = 0; t < 4; ++t) {  // the inline run keeps the documented boundaries
          if (!(seen[static_cast<size_t>(t)] == ThreadPool::chunk_range(inner, 4, t))) bad_inner_index.fetch_add(1);
        }
      }
    });
    EXPECT_EQ(wrong_thread.load(), 0);
    EXPECT_EQ(bad_inner_index.load(), 0);
    for (auto& v : visits) ASSERT_EQ(v.load(), 1);
  });
}

TEST(ThreadPoolTest, NestedExceptionPropagatesThroughBothLevels) {
  ThreadPool pool(3);
  EXPECT_THROW(pool.parallel_for(6,
                                 [&](int64_t, int64_t, int t) {
                                   pool.parallel_for(6, [&](int64_t, int64_t, int it) {
                                     if (t == 2 && it == 1) fail("inner");
                                   });
                                 }),
               Error);
}

// 0 + 1 + ... + (n - 1) by one parallel_for on `pool`: per-chunk partial sums in their own slots of `partial`
// (threads() long; the join orders the reads), added up by the caller. Tiny chunks, so the caller steals often.
int64_t sum_below(ThreadPool& pool, int64_t n, std::vector<int64_t>& partial) {
  pool.parallel_for(n, [&](int64_t b, int64_t e, int t) {
    int64_t s = 0;
    for (int64_t i = b; i < e; ++i) s += i;
    partial[static_cast<size_t>(t)] = s;
  });
  int64_t s = 0;
  for (int t = 0; t < std::min<int64_t>(pool.threads(), n); ++t) s += partial[static_cast<size_t>(t)];
  return s;
}

TEST(ThreadPoolTest, TenThousandRapidCallsDoNotDeadlock) {
  for (int T : {2, 3, 4, 8}) {
    const auto t0 = std::chrono::steady_clock::now();
    run_with_timeout("10000 rapid calls", 120, [T] {
      ThreadPool pool(T);
      std::vector<int64_t> partial(static_cast<size_t>(T));
      int64_t total = 0;
      for (int call = 0; call < 10000; ++call) {
        const int64_t n = 1 + call % 97;  // includes counts below T
        const int64_t s = sum_below(pool, n, partial);
        ASSERT_EQ(s, n * (n - 1) / 2) << "call " << call;
        total += s;
      }
      EXPECT_GT(total, 0);
    });
    std::printf("  T=%d: %.1f us per call\n", T,
                1e6 * std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count() / 10000);
  }
}

TEST(ThreadPoolTest, ConcurrentCallersOnOnePoolAreSafe) {
  run_with_timeout("concurrent callers", 120, [] {
    ThreadPool pool(3);
    auto caller = [&pool] {
      for (int call = 0; call < 2000; ++call) {
        std::atomic<int64_t> sum{0};
        pool.parallel_for(64, [&](int64_t b, int64_t e, int) {
          for (int64_t i = b; i < e; ++i) sum.fetch_add(i, std::memory_order_relaxed);
        });
        if (sum.load() != 64 * 63 / 2) return false;
      }
      return true;
    };
    auto a = std::async(std::launch::async, caller);
    auto b = std::async(std::launch::async, caller);
    EXPECT_TRUE(a.get());
    EXPECT_TRUE(b.get());
  });
}

TEST(ThreadPoolTest, NoHeapAllocationInSteadyState) {
#ifdef WAM_SANITIZER_BUILD
  GTEST_SKIP() << "the sanitizer runtime owns operator new; counting is off";
#endif
  ThreadPool pool(4);
  std::vector<double> data(4096, 1.0);
  std::vector<double> partial(4);
  auto body = [&](int64_t b, int64_t e, int t) {
    double s = 0;
    for (int64_t i = b; i < e; ++i) s += data[static_cast<size_t>(i)];
    partial[static_cast<size_t>(t)] = s;
  };
  const std::function<void(int64_t, int64_t, int)> as_function = body;  // built once, outside the count
  for (int i = 0; i < 100; ++i) {  // warm-up
    pool.parallel_for(4096, body);
    pool.parallel_for_aligned(4096, 16, body);
  }
  const int64_t before = testing::allocation_count();
  for (int i = 0; i < 1000; ++i) {
    pool.parallel_for(static_cast<int64_t>(data.size()), body);
    pool.parallel_for_aligned(4000, 16, body);
    pool.parallel_for(3, as_function);
    pool.parallel_for(1, body);  // inline path
  }
  // The blocking path too: let the workers fall asleep between calls.
  for (int i = 0; i < 20; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(1));
    pool.parallel_for(4096, body);
  }
  const int64_t after = testing::allocation_count();
  EXPECT_EQ(after - before, 0) << "parallel_for allocated on the heap";
  EXPECT_DOUBLE_EQ(partial[0] + partial[1] + partial[2] + partial[3], 4096.0);
  // Sanity check that the counter works at all.
  auto* probe = new int(7);
  EXPECT_GT(testing::allocation_count(), after);
  delete probe;
}

TEST(ThreadPoolTest, ResultsAreBitwiseReproducible) {
  std::vector<float> data(100003);
  for (size_t i = 0; i < data.size(); ++i) data[i] = 1.0f / static_cast<float>(i + 1);
  auto reduce = [&](ThreadPool& pool) {
    std::vector<float> partial(static_cast<size_t>(pool.threads()), 0.0f);
    pool.parallel_for(static_cast<int64_t>(data.size()), [&](int64_t b, int64_t e, int t) {
      float s = 0;
      for (int64_t i = b; i < e; ++i) s += data[static_cast<size_t>(i)];
      partial[static_cast<size_t>(t)] = s;
    });
    float total = 0;
    for (float p : partial) total += p;
    return total;
  };
  ThreadPool pool(4);
  const float first = reduce(pool);
  for (int i = 0; i < 50; ++i) ASSERT_EQ(reduce(pool), first);
  // The same number of threads via nested (inline) execution gives the same bits.
  float nested = 0;
  pool.parallel_for(1, [&](int64_t, int64_t, int) { nested = reduce(pool); });
  EXPECT_EQ(nested, first);
}

TEST(ThreadPoolTest, IdleWorkersSleep) {
  ThreadPool pool(4);
  pool.parallel_for(100, [](int64_t, int64_t, int) {});
  std::this_thread::sleep_for(std::chrono::milliseconds(20));  // let them go to sleep
  const double cpu0 = process_cpu_seconds();
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  const double idle_cpu = process_cpu_seconds() - cpu0;
  EXPECT_LT(idle_cpu, 0.05) << "idle workers burned " << idle_cpu << " s of CPU in 0.3 s";
}

TEST(ThreadPoolTest, CallerBlocksWhileWaitingForASlowChunk) {
  ThreadPool pool(2);
  const double cpu0 = thread_cpu_seconds();
  const auto wall0 = std::chrono::steady_clock::now();
  pool.parallel_for(2, [](int64_t, int64_t, int t) {
    if (t == 1) std::this_thread::sleep_for(std::chrono::milliseconds(300));
  });
  const double wall = std::chrono::duration<double>(std::chrono::steady_clock::now() - wall0).count();
  const double caller_cpu = thread_cpu_seconds() - cpu0;
  EXPECT_GE(wall, 0.29);
  EXPECT_LT(caller_cpu, 0.05) << "the caller spun for " << caller_cpu << " s while waiting";
}

// A worker that cannot be started (here: the allocation of its std::thread state fails) is a wam::Error naming
// it, after the workers already started are joined; not an escaped std::bad_alloc, nor std::terminate for a
// joinable thread destroyed with the pool.
TEST(ThreadPoolTest, AWorkerThatCannotStartIsAnError) {
#ifdef WAM_SANITIZER_BUILD
  GTEST_SKIP() << "the sanitizer runtime owns operator new; allocation failures cannot be injected";
#endif
  struct Disarm {
    ~Disarm() { testing::fail_allocation_at = -1; }
  } disarm;
  // A pool of 3 allocates its workers' array, then one thread state per worker: fail the first's or the second's.
  for (int failed = 1; failed <= 2; ++failed) {
    testing::fail_allocation_at = testing::allocation_count() + 1 + failed;
    try {
      ThreadPool pool(3);
      ADD_FAILURE() << "the pool started although worker " << failed << " could not";
    } catch (const Error& e) {
      EXPECT_NE(std::string(e.what()).find("cannot start worker thread " + std::to_string(failed) + " of 2"), std::string::npos)
          << e.what();
    }
    testing::fail_allocation_at = -1;
  }
  ThreadPool pool(3);  // and the next pool starts
  std::atomic<int> chunks{0};
  pool.parallel_for(3, [&](int64_t, int64_t, int) { chunks.fetch_add(1); });
  EXPECT_EQ(chunks.load(), 3);
}

TEST(ThreadPoolTest, DestructorWithIdleWorkersReturnsPromptly) {
  run_with_timeout("destructor", 30, [] {
    for (int T : {2, 4, 16}) {
      auto pool = std::make_unique<ThreadPool>(T);
      pool->parallel_for(1000, [](int64_t, int64_t, int) {});
      std::this_thread::sleep_for(std::chrono::milliseconds(50));  // workers are asleep now
      const auto t0 = std::chrono::steady_clock::now();
      pool.reset();
      const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
      EXPECT_LT(seconds, 1.0) << "T=" << T;
    }
    // Never used, and destroyed right after a call (workers still spinning).
    { ThreadPool unused(8); }
    {
      ThreadPool busy(4);
      busy.parallel_for(16, [](int64_t, int64_t, int) {});
    }
  });
}

// A worker that read an offer, was preempted before taking it, and found the ticket moved on when it resumed
// (the caller had stolen the chunk, finished the call and begun the destructor) used to mark the shutdown ticket
// as seen and sleep through it: the destructor's join hung. The window is a few instructions wide, so this
// repeats the pattern (calls of tiny chunks, which the caller steals often, then destruction) for 3 s: the old
// code hung in 4 of 10 runs of this test on a 2-core VM, and in 10 of 10 under TSan (scripts/sanitize tsan).
TEST(ThreadPoolTest, DestructionRightAfterStolenChunksDoesNotHang) {
  run_with_timeout("destruction after stolen chunks", 60, [] {
    const auto t0 = std::chrono::steady_clock::now();
    int rounds = 0;
    for (; rounds < 1000 || std::chrono::steady_clock::now() - t0 < std::chrono::seconds(3); ++rounds) {
      ThreadPool pool(4);
      std::vector<int64_t> partial(4);
      for (int call = 0; call < 20; ++call) {
        const int64_t n = 1 + (7 * rounds + call) % 97;
        ASSERT_EQ(sum_below(pool, n, partial), n * (n - 1) / 2) << "round " << rounds << ", call " << call;
      }
    }
    std::printf("  %d pools created, used and destroyed\n", rounds);
  });
}

}  // namespace
}  // namespace wam
