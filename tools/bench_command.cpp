#include <algorithm>
#include <chrono>
#include <cmath>
#include <iomanip>
#include <iostream>
#include <fstream>
#include <nlohmann/json.hpp>

#include "base/error.h"
#include "runtime/engine_runner.h"
#include "tools/commands.h"

namespace wam {
namespace {

using nlohmann::json;
using Clock = std::chrono::steady_clock;

double ms_since(Clock::time_point start) { return std::chrono::duration<double, std::milli>(Clock::now() - start).count(); }

// p50 / p90 / p99 / max by the nearest-rank rule.
json percentiles(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  auto rank = [&](double p) { return v[std::min(v.size() - 1, size_t(std::ceil(p * double(v.size()))) - (p > 0 ? 1 : 0))]; };
  return {{"p50", rank(0.50)}, {"p90", rank(0.90)}, {"p99", rank(0.99)}, {"max", v.back()}};
}

}  // namespace

Command add_bench_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("bench", "time prologue, steps and whole calls of a bundle per budget (fixed budgets)");
  struct Args {
    std::string model, budgets = "1,2,4,10", json_file, isa;
    int calls = 20, warmup = 3, threads = ThreadPool::default_threads();
  };
  auto a = std::make_shared<Args>();
  cmd->add_option("model", a->model, "bundle (.wamb)")->required();
  cmd->add_option("--budgets", a->budgets, "comma-separated budgets to time")->default_val("1,2,4,10");
  cmd->add_option("--calls", a->calls, "timed calls per budget")->default_val(20);
  cmd->add_option("--warmup", a->warmup, "untimed calls first")->default_val(3);
  cmd->add_option("--threads", a->threads, "threads of the engine's pool");
  cmd->add_option("--isa", a->isa, "force a kernel ISA");
  cmd->add_option("--json", a->json_file, "write the results as JSON to this file");
  return {cmd, [a] {
    if (a->calls < 1 || a->warmup < 0) fail("--calls must be >= 1 and --warmup >= 0");
    std::optional<kernels::Isa> isa;
    if (!a->isa.empty() && !(isa = kernels::isa_from_name(a->isa))) fail("--isa: unknown ISA '", a->isa, "'");
    const auto model = EngineModel::load(a->model, EngineOptions{isa, a->threads});
    std::vector<int> budgets;
    for (size_t pos = 0; pos <= a->budgets.size();) {
      const size_t comma = std::min(a->budgets.find(',', pos), a->budgets.size());
      budgets.push_back(parse_fixed_policy("fixed:" + a->budgets.substr(pos, comma - pos), model->config().budgets));
      pos = comma + 1;
    }
    EngineSession session(model);
    json rows = json::array();
    std::cout << "isa " << kernels::isa_name(model->isa()) << ", " << a->threads << " threads, " << a->calls << " calls per budget after "
              << a->warmup << " warm-up\n"
              << std::left << std::setw(8) << "budget" << std::setw(14) << "prologue p50" << std::setw(12) << "step p50" << std::setw(12)
              << "step p99" << std::setw(12) << "call p50" << std::setw(12) << "call p90" << std::setw(12) << "call p99" << "step GFLOP/s\n";
    const double step_flops = double(model->step(0).stats().flops);
    for (int budget : budgets) {
      std::vector<double> prologue_ms, step_ms, call_ms;
      for (int call = 0; call < a->warmup + a->calls; ++call) {
        TensorMap generated;
        const CallInputs in = complete_inputs(model->config(), {}, uint64_t(call), generated);  // varied inputs
        CallTimings t;
        const auto start = Clock::now();
        session.run_fixed(in, budget, &t);
        const double total = ms_since(start);
        if (call < a->warmup) continue;
        prologue_ms.push_back(t.prologue_ms);
        step_ms.insert(step_ms.end(), t.step_ms.begin(), t.step_ms.end());
        call_ms.push_back(total);
      }
      const json step = percentiles(step_ms), callp = percentiles(call_ms), pro = percentiles(prologue_ms);
      const double gflops = step_flops / (step["p50"].get<double>() * 1e6);
      std::cout << std::left << std::setw(8) << budget << std::setw(14) << pro["p50"].get<double>() << std::setw(12) << step["p50"].get<double>()
                << std::setw(12) << step["p99"].get<double>() << std::setw(12) << callp["p50"].get<double>() << std::setw(12)
                << callp["p90"].get<double>() << std::setw(12) << callp["p99"].get<double>() << gflops << "\n";
      rows.push_back({{"budget", budget}, {"evaluations", budget}, {"prologue_ms", pro}, {"step_ms", step}, {"call_ms", callp},
                      {"step_gflops", gflops}});
    }
    if (!a->json_file.empty()) {
      const json out = {{"isa", std::string(kernels::isa_name(model->isa()))}, {"threads", a->threads}, {"budgets", rows},
                        {"policies", json::array()}, {"note", "adaptive and gate policies are not built yet (runtime issue)"}};
      std::ofstream file(a->json_file);
      file << out.dump(2) << "\n";
      if (!file) fail(a->json_file, ": cannot write");
    }
    return 0;
  }};
}

}  // namespace wam
