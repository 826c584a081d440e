// GEMM benchmarks: the engine's kernels ("ours") against the installed peers at the DiT's projection shapes.
//
//   gemm/m:M/k:K/n:N/dtype:D/threads:T/impl:I       weights warm (one packed copy, reused every call); M = 120
//                                                   at the real-size prologue's shapes, bf16
//   gemm_cold/m:32/k:K/n:N/dtype:D/threads:T/impl:I  ~512 MiB of weight copies cycled: each call reads DRAM
//   probe/clock, probe/fma_f32, probe/dpbf16        the single-core clock and FMA / vdpbf16ps rates
//
// Counters: gflops (2 m n k per call), err (worst sampled relative error vs a double dot product), and for the
// cold variant weight_gbps (bytes of the weights each call streams). The label names the kernel or primitive.
// Flags: the benchmark library's, plus --isa=NAME (or env WAM_ISA) to run ours on a lower ISA.
#include <cstdio>
#include <cstdlib>
#include <map>
#include <memory>
#include <string>
#include <tuple>
#include <vector>

#include "base/error.h"
#include "bench/bench_common.h"

namespace wam::bench {

#ifndef WAM_BENCH_ONEDNN
std::unique_ptr<Runner> make_onednn(const Problem&, Dtype, int, int, std::string* why) {
  *why = "built without oneDNN";
  return nullptr;
}
#endif
#ifndef WAM_BENCH_OPENBLAS
std::unique_ptr<Runner> make_openblas(const Problem&, Dtype, int, std::string* why) {
  *why = "built without OpenBLAS";
  return nullptr;
}
#endif
#ifndef WAM_BENCH_EIGEN
std::unique_ptr<Runner> make_eigen(const Problem&, Dtype, int, std::string* why) {
  *why = "built without Eigen";
  return nullptr;
}
#endif

namespace {

struct Case {
  std::string op;  // gemm | gemm_cold
  int64_t m, k, n;
  Dtype dtype;
  int threads;
  std::string impl;
  int copies = 1;
};

std::string case_name(const Case& c) {
  return c.op + "/m:" + std::to_string(c.m) + "/k:" + std::to_string(c.k) + "/n:" + std::to_string(c.n) +
         "/dtype:" + dtype_name(c.dtype) + "/threads:" + std::to_string(c.threads) + "/impl:" + c.impl;
}

const Problem& problem(int64_t m, int64_t k, int64_t n) {
  static std::map<std::tuple<int64_t, int64_t, int64_t>, std::unique_ptr<Problem>> cache;
  auto& p = cache[{m, k, n}];
  if (!p) p = std::make_unique<Problem>(make_problem(m, k, n));
  return *p;
}

std::unique_ptr<Runner> make_runner(const Case& c, std::string* why) {
  const Problem& p = problem(c.m, c.k, c.n);
  if (c.impl == "ours") return make_ours(p, c.dtype, c.threads, c.copies);
  if (c.impl == "onednn") return make_onednn(p, c.dtype, c.threads, c.copies, why);
  if (c.impl == "openblas") return make_openblas(p, c.dtype, c.threads, why);
  if (c.impl == "eigen") return make_eigen(p, c.dtype, c.threads, why);
  *why = "unknown impl " + c.impl;
  return nullptr;
}

struct Prepared {
  std::unique_ptr<Runner> runner;
  std::string why;
  double err = -1;
  bool warmed = false;
};

// Runners are made on first use (a filtered run builds only what it runs) and kept: with repetitions and
// random interleaving a case runs several times, and packing / reordering is convert-time work.
Prepared& prepared(const Case& c) {
  static std::map<std::string, Prepared> cache;
  Prepared& pr = cache[case_name(c) + "#" + std::to_string(c.copies)];
  if (!pr.runner && pr.why.empty()) {
    pr.runner = make_runner(c, &pr.why);
    if (pr.runner) {
      pr.runner->prepare();
      pr.runner->run(0);
      pr.err = check_error(problem(c.m, c.k, c.n), c.dtype, pr.runner->c(), c.n);
    }
  }
  return pr;
}

void run_case(benchmark::State& state, const Case& c) {
  Prepared& pr = prepared(c);
  if (!pr.runner) {
    state.SkipWithError(pr.why.c_str());
    return;
  }
  if (pr.err > 1e-3) {
    const std::string msg = "wrong result: relative error " + std::to_string(pr.err);
    state.SkipWithError(msg.c_str());
    return;
  }
  Runner& r = *pr.runner;
  r.prepare();
  // Warm-up: one full pass over the cold copies the first time (page faults, TLB), one call on every later run
  // (the library calls this function several times while it sizes the iteration count).
  if (!pr.warmed)
    for (int i = 0; i < c.copies; ++i) r.run(i);
  pr.warmed = true;
  r.run(0);
  int copy = 0;
  for (auto _ : state) {
    r.run(copy);
    if (++copy == c.copies) copy = 0;
    benchmark::ClobberMemory();
  }
  const double flops = 2.0 * double(c.m) * double(c.n) * double(c.k);
  state.counters["gflops"] = benchmark::Counter(flops / 1e9, benchmark::Counter::kIsIterationInvariantRate);
  state.counters["err"] = pr.err;
  if (c.copies > 1) {
    state.counters["weight_gbps"] =
        benchmark::Counter(double(r.weight_bytes()) / 1e9, benchmark::Counter::kIsIterationInvariantRate);
    state.counters["copies"] = c.copies;
  }
  std::string label = r.info();
  if (c.impl == "ours") label += " isa=" + std::string(kernels::isa_name(ours_isa()));
  state.SetLabel(label);
}

void register_case(const Case& c) {
  benchmark::RegisterBenchmark(case_name(c).c_str(), [c](benchmark::State& s) { run_case(s, c); })
      ->UseRealTime()
      ->Unit(benchmark::kMillisecond);
}

void register_all() {
  const std::vector<int64_t> ms = {16, 32, 64, 256, 1024};
  const std::vector<std::pair<int64_t, int64_t>> shapes = {{1024, 3072}, {3072, 1024}, {1024, 4096}, {4096, 1024}, {3072, 3072}};
  std::vector<std::string> f32_impls = {"ours"}, bf16_impls = {"ours"};
#ifdef WAM_BENCH_ONEDNN
  f32_impls.push_back("onednn");
  {
    // Register oneDNN bf16 only if it has a real (non-reference) implementation on this CPU.
    std::string why;
    const Problem tiny = make_problem(16, 64, 64);
    if (make_onednn(tiny, Dtype::bf16, 1, 1, &why)) bf16_impls.push_back("onednn");
    else std::fprintf(stderr, "gemm_bench: no onednn bf16: %s\n", why.c_str());
  }
#endif
#ifdef WAM_BENCH_OPENBLAS
  f32_impls.push_back("openblas");
#ifdef WAM_BENCH_OPENBLAS_SBGEMM
  bf16_impls.push_back("openblas");
#endif
#endif
#ifdef WAM_BENCH_EIGEN
  f32_impls.push_back("eigen");
#endif
  for (Dtype dtype : {Dtype::f32, Dtype::bf16})
    for (int threads : {1, 2})
      for (int64_t m : ms)
        for (auto [k, n] : shapes)
          for (const std::string& impl : dtype == Dtype::f32 ? f32_impls : bf16_impls)
            register_case({"gemm", m, k, n, dtype, threads, impl});

  // The real-size prologue (wam synth --preset full): the video expert, 3072 wide with a 14336-wide FFN, over the
  // first frame's 120 tokens (q/k/v merged, one 3072 x 3072 projection, the FFN's up and down), bf16 only.
  for (int threads : {1, 2})
    for (auto [k, n] : std::vector<std::pair<int64_t, int64_t>>{{3072, 9216}, {3072, 3072}, {3072, 14336}, {14336, 3072}})
      for (const std::string& impl : bf16_impls) register_case({"gemm", 120, k, n, Dtype::bf16, threads, impl});

  // Cold weights: M = 32 at every shape, ~512 MiB of copies cycled so that every call streams its weight from DRAM.
  for (Dtype dtype : {Dtype::f32, Dtype::bf16})
    for (int threads : {1, 2})
      for (const std::string& impl : {std::string("ours"), std::string("onednn")}) {
        if (impl == "onednn" && std::find(bf16_impls.begin(), bf16_impls.end(), impl) == bf16_impls.end() &&
            dtype == Dtype::bf16)
          continue;
#ifndef WAM_BENCH_ONEDNN
        if (impl == "onednn") continue;
#endif
        for (auto [k, n] : shapes) {
          const int64_t bytes = k * n * (dtype == Dtype::f32 ? 4 : 2);
          const int copies = int((512ll << 20) / bytes);
          register_case({"gemm_cold", 32, k, n, dtype, threads, impl, copies});
        }
      }

  benchmark::RegisterBenchmark("probe/clock", [](benchmark::State& s) {
    double ghz = 0;
    for (auto _ : s) ghz = probe_clock_ghz();
    s.counters["ghz"] = ghz;
  })->Iterations(1);
  benchmark::RegisterBenchmark("probe/fma_f32", [](benchmark::State& s) {
    double g = 0;
    for (auto _ : s) g = probe_fma_gflops();
    s.counters["gflops"] = g;
  })->Iterations(1);
  benchmark::RegisterBenchmark("probe/dpbf16", [](benchmark::State& s) {
    double g = 0;
    for (auto _ : s) g = probe_dpbf16_gflops();
    s.counters["gflops"] = g;
  })->Iterations(1);
}

}  // namespace
}  // namespace wam::bench

int main(int argc, char** argv) {
  try {
    wam::bench::parse_isa_flag(&argc, argv);
    (void)wam::bench::ours_isa();  // fail early on a forced ISA this host lacks
  } catch (const wam::Error& e) {
    std::fprintf(stderr, "gemm_bench: %s\n", e.what());
    return 2;
  }
  wam::bench::register_all();
  benchmark::Initialize(&argc, argv);
  if (benchmark::ReportUnrecognizedArguments(argc, argv)) return 1;
  benchmark::RunSpecifiedBenchmarks();
  benchmark::Shutdown();
  return 0;
}
