// What the profiler costs: one plan of a bundle (a denoising step by default) run many times without and
// with a Profiler attached, in interleaved rounds (the order alternates, so drift and turbo hit both sides),
// reporting the median per-round ratio. Runs at the Plan level, the way a session runs its plans: the
// prologue once for the context, then the measured plan reading it in place.
//   profiler_overhead BUNDLE [--plan step|prologue|scheduler] [--rounds 21] [--runs 200] [--threads N] [--trace FILE]
#include <CLI/CLI.hpp>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <iostream>
#include <map>
#include <vector>

#include "base/error.h"
#include "engine/arena.h"
#include "engine/plan.h"
#include "engine/profiler.h"
#include "runtime/bundle.h"

namespace {

using Clock = std::chrono::steady_clock;

// Inputs whose values do not matter for timing but must be finite: a fixed ramp in [-1, 1]; masks all visible.
void fill_inputs(const wam::Plan& plan, std::byte* arena) {
  for (const auto& [name, slot] : plan.inputs()) {
    std::byte* at = arena + slot.offset;
    if (slot.dtype == wam::DType::F32) {
      float* x = reinterpret_cast<float*>(at);
      const int64_t n = wam::numel(slot.shape);
      for (int64_t i = 0; i < n; ++i) x[i] = float((i * 7919) % 2001) / 1000.0f - 1.0f;
    } else {
      std::memset(at, 1, slot.bytes());
    }
  }
}

double median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  const size_t n = v.size();
  return n % 2 ? v[n / 2] : 0.5 * (v[n / 2 - 1] + v[n / 2]);
}

double percentile(std::vector<double> v, double q) {
  std::sort(v.begin(), v.end());
  return v[size_t(q * double(v.size() - 1))];
}

int run(int argc, char** argv) {
  CLI::App app{"Profiler overhead on one plan of a bundle"};
  std::string bundle_path, which = "step";
  std::string trace;
  int rounds = 21, runs = 200, threads = wam::ThreadPool::default_threads();
  app.add_option("bundle", bundle_path, "a .wamb bundle")->required();
  app.add_option("--plan", which, "step (the preview's), prologue or scheduler")->check(CLI::IsMember({"step", "prologue", "scheduler"}));
  app.add_option("--rounds", rounds, "interleaved rounds")->check(CLI::PositiveNumber);
  app.add_option("--runs", runs, "plan runs per side per round")->check(CLI::PositiveNumber);
  app.add_option("--threads", threads, "pool threads")->check(CLI::PositiveNumber);
  app.add_option("--trace", trace, "also write the Chrome trace of one profiled call (prologue, step, scheduler) here and print its summary");
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e);
  }

  const wam::Bundle bundle = wam::Bundle::open(bundle_path);
  wam::WeightStorePacked weights(bundle.plain_weights(), bundle.gemm_dtype(), &bundle.packed_weights());
  const wam::kernels::Isa isa = wam::kernels::choose_isa(std::nullopt);
  wam::PlanOptions options{bundle.gemm_dtype(), isa, threads, {}};
  auto prologue = wam::Plan::build(bundle.prologue(), weights, options);
  auto scheduler = wam::Plan::build(bundle.scheduler(), weights, options);
  for (const auto& [name, slot] : prologue->outputs()) options.external_inputs.push_back(name);
  auto step = wam::Plan::build(bundle.step(0), weights, options);

  wam::ThreadPool pool(threads);
  const size_t scratch = std::max({prologue->scratch_floats_per_thread(), step->scratch_floats_per_thread(), scheduler->scratch_floats_per_thread()});
  wam::Arena context(prologue->arena_bytes(), scratch * size_t(threads));
  wam::Arena work(std::max(step->arena_bytes(), scheduler->arena_bytes()), scratch * size_t(threads));
  fill_inputs(*prologue, context.data());
  prologue->run(context.data(), context.scratch(), pool);
  std::vector<const void*> externals;
  for (const std::string& name : step->external_inputs()) externals.push_back(context.data() + prologue->output(name).offset);

  const wam::Plan& plan = which == "step" ? *step : which == "prologue" ? *prologue : *scheduler;
  wam::Arena& arena = which == "prologue" ? context : work;
  const void* const* ext = which == "step" ? externals.data() : nullptr;
  const char* label = which == "step" ? bundle.intervals().front().label.c_str() : which.c_str();
  if (which != "prologue") fill_inputs(plan, arena.data());

  // One probe run counts the events per run.
  size_t per_run = 0;
  std::map<std::string, size_t> kinds;
  {
    wam::Profiler probe;
    {
      wam::ProfileScope scope(&probe, wam::ProfileKind::step, label, plan.name().c_str());
      plan.run(arena.data(), arena.scratch(), pool, ext, &probe);
    }
    per_run = probe.recorded();
    for (const wam::ProfileEvent& e : probe.events()) ++kinds[std::string(wam::profile_kind_name(e.kind))];
  }
  // A round's worth: every op, a step, and at most one chunk per worker per op (how many workers take part
  // varies from run to run). The traced call needs less than that.
  const size_t most_per_run = plan.stats().steps * size_t(threads) + 1;
  wam::Profiler profiler(std::max(most_per_run, (prologue->stats().steps + step->stats().steps + scheduler->stats().steps) * size_t(threads) + 4) *
                         size_t(runs + 1));

  // Each run is timed on its own too: on a shared host the low percentiles of single runs are the ones that
  // preemption did not touch.
  std::vector<double> off_runs, on_runs;
  auto side = [&](wam::Profiler* p) {
    std::vector<double>& times = p ? on_runs : off_runs;
    if (p) p->clear();
    plan.run(arena.data(), arena.scratch(), pool, ext, p);  // warm
    double total = 0;
    for (int i = 0; i < runs; ++i) {
      const auto start = Clock::now();
      {
        wam::ProfileScope scope(p, wam::ProfileKind::step, label, plan.name().c_str());
        plan.run(arena.data(), arena.scratch(), pool, ext, p);
      }
      times.push_back(std::chrono::duration<double, std::micro>(Clock::now() - start).count());
      total += times.back();
    }
    return total / runs;
  };
  std::vector<double> off, on, ratio;
  for (int r = 0; r < rounds; ++r) {
    double without = 0, with = 0;
    if (r % 2 == 0) without = side(nullptr), with = side(&profiler);
    else with = side(&profiler), without = side(nullptr);
    off.push_back(without), on.push_back(with), ratio.push_back(with / without);
  }
  if (profiler.dropped()) wam::fail("profiler_overhead: the profiler dropped ", profiler.dropped(), " events");

  // What one op event costs the caller alone (a clock read and a record: Plan::run begins each op where the
  // previous ended), which noise on a shared host cannot hide; x events per run, it predicts the overhead.
  const int kEvents = 100000;
  wam::Profiler alone(kEvents);
  std::vector<double> per_event;
  for (int r = 0; r < 5; ++r) {
    alone.clear();
    wam::ProfileEvent e;
    e.name = "event";
    const auto start = Clock::now();
    int64_t begin = alone.now();
    for (int i = 0; i < kEvents; ++i) {
      e.begin_ns = begin, e.end_ns = alone.now();
      alone.record(e);
      begin = e.end_ns;
    }
    per_event.push_back(std::chrono::duration<double, std::nano>(Clock::now() - start).count() / kEvents);
  }
  const double event_ns = median(per_event);

  std::printf("bundle %s, plan %s (%s, %zu steps), %d threads, ISA %s, %d rounds x %d runs per side\n", bundle_path.c_str(),
              plan.name().c_str(), label, plan.stats().steps, threads, std::string(wam::kernels::isa_name(isa)).c_str(), rounds, runs);
  std::printf("events per run: %zu (", per_run);
  for (const auto& [kind, n] : kinds) std::printf(" %s %zu", kind.c_str(), n);
  std::printf(" )\n");
  std::printf("per run, median: without %.2f us, with %.2f us (%+.2f%%)\n", median(off_runs), median(on_runs),
              (median(on_runs) / median(off_runs) - 1) * 100);
  std::printf("per run, 10th percentile: without %.2f us, with %.2f us (%+.2f%%)\n", percentile(off_runs, 0.1),
              percentile(on_runs, 0.1), (percentile(on_runs, 0.1) / percentile(off_runs, 0.1) - 1) * 100);
  std::printf("per round (mean of %d runs): median of the with/without ratios %+.2f%% (min %+.2f%%, max %+.2f%%)\n", runs,
              (median(ratio) - 1) * 100, (*std::min_element(ratio.begin(), ratio.end()) - 1) * 100,
              (*std::max_element(ratio.begin(), ratio.end()) - 1) * 100);
  std::printf("one op event alone (a clock read and a record): %.1f ns; x %zu events per run = %.2f%% of the median run\n",
              event_ns, per_run, event_ns * double(per_run) / (median(off_runs) * 1e3) * 100);

  if (!trace.empty()) {
    profiler.clear();
    {
      wam::ProfileScope call(&profiler, wam::ProfileKind::call, "call");
      {
        wam::ProfileScope s(&profiler, wam::ProfileKind::step, "prologue", prologue->name().c_str());
        prologue->run(context.data(), context.scratch(), pool, nullptr, &profiler);
      }
      {
        wam::ProfileScope s(&profiler, wam::ProfileKind::step, bundle.intervals().front().label.c_str(), step->name().c_str());
        step->run(work.data(), work.scratch(), pool, externals.data(), &profiler);
      }
      fill_inputs(*scheduler, work.data());
      wam::ProfileScope s(&profiler, wam::ProfileKind::step, "scheduler", scheduler->name().c_str());
      scheduler->run(work.data(), work.scratch(), pool, nullptr, &profiler);
    }
    profiler.write_chrome_trace(trace);
    std::printf("wrote %s (%zu events); the call's summary:\n%s\n", trace.c_str(), profiler.recorded(), profiler.summary().dump(1).c_str());
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  try {
    return run(argc, argv);
  } catch (const wam::Error& e) {
    std::cerr << "error: " << e.what() << "\n";
    return 1;
  }
}
