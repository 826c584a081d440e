// Attention benchmarks: the engine's kernel_table(isa).attention at the ActionDiT's real shapes (24 heads x 128):
//   32 action queries over 152 keys (120 cached video + 32 action tokens), the 120 x 120 video prefix, and 32
//   queries over 129 context keys (cross-attention). Heads are split over the engine's ThreadPool.
//   attention/tq:TQ/tk:TK/heads:24/d:128/threads:T/impl:ours      counter gflops = 4 tq tk heads d per call
//   attention_cold/...  the same over ~256 MiB of K/V copies cycled, so that each call reads its keys and values
//                       from DRAM, as a denoising step reads the prefix's and the context's (written by the prologue)
// Flags: the benchmark library's, plus --isa=NAME (or env WAM_ISA).
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <random>
#include <string>
#include <vector>

#include "base/error.h"
#include "bench/bench_common.h"

namespace wam::bench {
namespace {

struct AttnCase {
  int64_t tq, tk, heads, d;
  int threads;
  bool cold = false;
};

constexpr size_t kColdBytes = size_t(256) << 20;  // well past an L3 (32 MiB per Zen 5 CCD)

void run_attention(benchmark::State& state, AttnCase c) {
  const int64_t width = c.heads * c.d;
  std::mt19937 rng(7);
  std::uniform_real_distribution<float> dist(-1.0f, 1.0f);
  auto fill = [&](size_t n) {
    std::vector<float> v(n);
    for (auto& x : v) x = dist(rng);
    return v;
  };
  const std::vector<float> q = fill(size_t(c.tq * width));
  // K and V of a copy side by side; cold cases cycle through copies of the first.
  const size_t kv = size_t(c.tk * width);
  const size_t copies = c.cold ? kColdBytes / (2 * kv * sizeof(float)) + 1 : 1;
  std::vector<float> kvs = fill(2 * kv);
  kvs.resize(2 * kv * copies);
  for (size_t i = 1; i < copies; ++i)
    std::copy(kvs.begin(), kvs.begin() + std::ptrdiff_t(2 * kv), kvs.begin() + std::ptrdiff_t(2 * kv * i));
  std::vector<float> out(size_t(c.tq * width));
  std::vector<std::vector<float>> scratch(size_t(c.threads), std::vector<float>(kernels::attention_scratch_floats(c.tk)));
  const kernels::KernelTable& table = kernels::kernel_table(ours_isa());
  ThreadPool& tp = pool(c.threads);

  kernels::AttentionArgs args;
  args.tq = c.tq;
  args.tk = c.tk;
  args.heads = c.heads;
  args.head_dim = c.d;
  args.q = q.data();
  args.ldq = args.ldk = args.ldv = args.ldo = width;
  args.scale = 1.0f / std::sqrt(float(c.d));
  args.out = out.data();
  size_t copy = 0;
  auto body = [&](int64_t begin, int64_t end, int thread) {
    kernels::AttentionArgs a = args;
    a.k = kvs.data() + 2 * kv * copy;
    a.v = a.k + kv;
    a.head_begin = begin;
    a.head_end = end;
    a.scratch = scratch[size_t(thread)].data();
    table.attention(a);
  };
  tp.parallel_for(c.heads, body);  // warm-up
  for (auto _ : state) {
    if (++copy == copies) copy = 0;
    tp.parallel_for(c.heads, body);
    benchmark::ClobberMemory();
  }
  const double flops = 4.0 * double(c.tq) * double(c.tk) * double(c.heads) * double(c.d);
  state.counters["gflops"] = benchmark::Counter(flops / 1e9, benchmark::Counter::kIsIterationInvariantRate);
  state.SetLabel(std::string(table.attention_name) + " isa=" + std::string(kernels::isa_name(ours_isa())));
}

void register_all() {
  const AttnCase shapes[] = {{32, 152, 24, 128, 1}, {120, 120, 24, 128, 1}, {32, 129, 24, 128, 1}};
  for (bool cold : {false, true})
    for (int threads : {1, 2})
      for (AttnCase c : shapes) {
        c.threads = threads;
        c.cold = cold;
        const std::string name = std::string(cold ? "attention_cold" : "attention") + "/tq:" + std::to_string(c.tq) +
                                 "/tk:" + std::to_string(c.tk) + "/heads:" + std::to_string(c.heads) +
                                 "/d:" + std::to_string(c.d) + "/threads:" + std::to_string(threads) + "/impl:ours";
        benchmark::RegisterBenchmark(name.c_str(), [c](benchmark::State& s) { run_attention(s, c); })
            ->UseRealTime()
            ->Unit(benchmark::kMicrosecond);
      }
}

}  // namespace
}  // namespace wam::bench

int main(int argc, char** argv) {
  try {
    wam::bench::parse_isa_flag(&argc, argv);
    (void)wam::bench::ours_isa();
  } catch (const wam::Error& e) {
    std::fprintf(stderr, "attention_bench: %s\n", e.what());
    return 2;
  }
  wam::bench::register_all();
  benchmark::Initialize(&argc, argv);
  if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1;
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
