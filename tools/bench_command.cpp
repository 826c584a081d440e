#include <algorithm>
#include <cctype>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <iomanip>
#include <iostream>
#include <map>
#include <numeric>
#include <nlohmann/json.hpp>
#include <thread>
#include <unistd.h>

#include "base/atomic_file.h"
#include "base/error.h"
#include "engine/profiler.h"
#include "runtime/engine_runner.h"
#include "runtime/policy.h"
#include "tools/bench_plot.h"
#include "tools/budget_list.h"
#include "tools/camera_files.h"
#include "tools/commands.h"
#include "tools/isa_flag.h"

namespace wam {
namespace {

using nlohmann::json;

// p50 / p90 / p99 / max by the nearest-rank rule.
json percentiles(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  auto rank = [&](double p) { return v[std::min(v.size() - 1, size_t(std::ceil(p * double(v.size()))) - (p > 0 ? 1 : 0))]; };
  return {{"p50", rank(0.50)}, {"p90", rank(0.90)}, {"p99", rank(0.99)}, {"max", v.back()}};
}

// What one row measures over its timed calls.
struct Samples {
  std::vector<double> prologue_ms, step_ms, call_ms, scheduler_ms;
  std::vector<double> canvas_ms, encoder_ms;  // with --images: each call's canvas and encoder (in call_ms)
  std::map<int, int> budgets;
  double evaluations = 0;
  int calls = 0;
  std::vector<PlotCall> plot;  // each timed call, for --plot
};

}  // namespace

Command add_bench_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("bench", "time prologue, steps and whole calls of a bundle per budget and per policy (with --images, the canvas and the image encoder too)");
  struct Args {
    std::string model, budgets = "1-10", policies, json_file, isa, plot, trace;
    std::vector<std::string> images;
    int calls = 20, warmup = 3, threads = ThreadPool::default_threads();
    double pause_s = 0;
    bool mlock = false;
  };
  auto a = std::make_shared<Args>();
  cmd->add_option("model", a->model, "bundle (.wamb)")->required();
  cmd->add_option("--budgets", a->budgets, "fixed budgets to time: a list and/or ranges, e.g. 1-10 or 1,2,4,10")->default_val("1-10");
  cmd->add_option("--policy", a->policies,
                  "policies to time over varied inputs: adaptive,gate (default: both; adaptive only if the bundle has a "
                  "scheduler, gate only if it has its ECDFs)");
  cmd->add_option("--images", a->images,
                  "camera images (PNG or JPEG), one per camera in the order of observation.canvas.cameras (comma-separated "
                  "or repeated): every call builds their canvas and encodes it to obs_latent (a bundle converted with --vae)")
      ->delimiter(',');
  cmd->add_option("--calls", a->calls, "timed calls per row")->default_val(20);
  cmd->add_option("--warmup", a->warmup, "untimed calls first, per row")->default_val(3);
  cmd->add_option("--threads", a->threads, "threads of the engine's pool");
  cmd->add_option("--pause", a->pause_s, "idle this many seconds before each timed call, as between episodes (default 0)");
  cmd->add_option("--isa", a->isa, "force a kernel ISA");
  cmd->add_flag("--mlock", a->mlock, "lock the bundle's weights in memory (mlock) so they cannot be paged out");
  cmd->add_option("--json", a->json_file, "write the results as JSON to this file");
  cmd->add_option("--plot", a->plot, "draw call latency against budget, with the policies' points, to this PNG");
  cmd->add_option("--trace", a->trace, "profile the timed calls: Chrome trace JSON here, per-op summary in --json");
  return {cmd, [a] {
    if (a->calls < 1 || a->warmup < 0) fail("--calls must be >= 1 and --warmup >= 0");
    if (!(a->pause_s >= 0 && a->pause_s <= 3600)) fail("--pause: expected 0 to 3600 seconds, got ", a->pause_s);
    namespace fs = std::filesystem;
    if (!a->plot.empty() && fs::path(a->plot).extension() != ".png") fail("--plot: ", a->plot, ": expected a .png file name");
    for (const std::string& f : {a->plot, a->json_file, a->trace})  // fail before minutes of timing, not after
      if (!f.empty() && !fs::is_directory(fs::absolute(f).parent_path())) fail(f, ": its directory does not exist");
    const std::optional<kernels::Isa> isa = parse_isa_flag(a->isa);
    const auto model = EngineModel::load(a->model, EngineOptions{isa, a->threads, true, a->mlock});
    const ModelConfig& config = model->config();
    if (const size_t off = model->bundle().misaligned_packed_weights())
      std::cerr << "bench: " << off << " of " << model->bundle().packed_weights().size() << " packed weights in " << a->model
                << " are not 64-byte aligned (written by an older wam): its GEMMs run slower; convert it again\n";
    // --images: read once; every call (warm-up and timed) builds the canvas and runs the encoder on them.
    CameraFiles files;
    std::vector<CameraImage> cameras;
    if (!a->images.empty()) {
      model->encoder();  // names --vae when the bundle has none
      const size_t expected = config.canvas->cameras.size();
      if (a->images.size() != expected) {
        std::string names;
        for (const auto& camera : config.canvas->cameras) names += (names.empty() ? "" : ", ") + camera.name;
        fail("--images: ", a->images.size(), " image", a->images.size() == 1 ? "" : "s", ", expected ", expected, " (one per camera: ",
             names, ")");
      }
      files = read_camera_files(a->images);
      cameras = files.cameras();
    }
    const bool images = !cameras.empty();
    std::vector<Policy> rows;
    for (int k : parse_budget_list(a->budgets)) rows.push_back({Policy::Kind::fixed, k});
    const bool has_gate = model->bundle().stats().has_gate();
    if (a->policies.empty()) {
      if (config.has_scheduler) rows.push_back({Policy::Kind::adaptive, 0});
      else std::cerr << "adaptive: not timed, " << a->model << " has no scheduler (" << no_scheduler_reason(config) << ")\n";
      if (has_gate) rows.push_back({Policy::Kind::gate, 0});
      else std::cerr << "gate: not timed, " << a->model << " has no gate ECDFs (stats.json's gate section)\n";
    } else {
      for (size_t pos = 0; pos <= a->policies.size();) {
        const size_t comma = std::min(a->policies.find(',', pos), a->policies.size());
        Policy policy = with_context("--policy", [&] { return Policy::parse(a->policies.substr(pos, comma - pos)); });
        if (policy.kind == Policy::Kind::model_default) policy = default_policy(config, model->bundle().manifest().at("budgets").get<std::vector<int>>());
        if (policy.kind == Policy::Kind::adaptive && !config.has_scheduler)
          fail("--policy: adaptive needs a scheduler; ", a->model, " has none (", no_scheduler_reason(config), ")");
        rows.push_back(policy);
        pos = comma + 1;
      }
    }

    EngineSession session(model);
    CallOutputs out(config);
    std::unique_ptr<Profiler> profiler;
    if (!a->trace.empty()) profiler = std::make_unique<Profiler>(size_t(1) << 20);
    const double step_flops = double(model->step(0).stats().flops);
    std::cout << "isa " << kernels::isa_name(model->isa()) << ", " << a->threads << " threads, " << a->calls << " calls per row after "
              << a->warmup << " warm-up" << (a->pause_s > 0 ? cat(", each after a pause of ", a->pause_s, " s") : std::string())
              << "; rows interleaved call by call (round-robin, each round's inputs shared by every row, seed = round, one "
                 "instruction for the whole run, as in an episode); weights "
              << (a->mlock ? "locked in memory (--mlock)" : "not locked")
              << (images ? cat("; every call encodes ", cameras.size(), " camera images (canvas ", config.canvas->height, " x ",
                               config.canvas->width, ", the VAE encoder's ", std::setprecision(4),
                               double(model->encoder().stats().flops) / 1e9, " GFLOP)")
                         : std::string())
              << "\n"
              << std::left << std::setw(10) << "policy" << std::setw(9) << "budget";
    if (images) std::cout << std::setw(11) << "canvas p50" << std::setw(13) << "encoder p50";
    std::cout << std::setw(13) << "prologue p50" << std::setw(10)
              << "step p50" << std::setw(10) << "step p99" << std::setw(10) << "call p50" << std::setw(10) << "call p90" << std::setw(10)
              << "call p99" << std::setw(9) << "p99/p50" << std::setw(11) << "sched p50" << "step GFLOP/s\n";
    const bool tty = isatty(STDERR_FILENO);  // a live progress line on a terminal, a line per call round otherwise
    // The rows are interleaved call by call: round i runs every row once on the same inputs (seed i), each round
    // starting one row later, so that host drift (a neighbour's load, pages reclaimed) lands on all rows alike
    // instead of on whichever rows ran last. Each row records the positions of its timed calls in the run.
    const bool any_gate = std::any_of(rows.begin(), rows.end(), [](const Policy& p) { return p.kind == Policy::Kind::gate; });
    std::vector<Samples> samples(rows.size());
    std::vector<json> sequence(rows.size(), json::array());
    // One instruction for the run, as in an episode: the rows' prologues keep its stage (RunOptions::
    // reuse_instruction). What that saves is timed once a round: a prologue that recomputes it.
    TensorMap episode;
    {
      TensorMap generated;
      const CallInputs first = complete_inputs(config, {}, 0, generated);
      episode = {{"text", first.text}, {"text_mask", first.text_mask}};
    }
    std::vector<double> instruction_ms, recomputed_prologue_ms;
    int position = 0;
    const int rounds = a->warmup + a->calls;
    for (int call = 0; call < rounds; ++call) {
      if (tty) std::cerr << "\rbench: round " << call + 1 << "/" << rounds << " (" << rows.size() << " rows each)" << std::flush;
      else if (call == 0 || call == a->warmup || call + 1 == rounds)
        std::cerr << "bench: round " << call + 1 << "/" << rounds << (call < a->warmup ? " (warm-up)" : "") << ", " << rows.size()
                  << " rows each\n";
      TensorMap generated;
      const CallInputs in = complete_inputs(config, episode, uint64_t(call), generated, any_gate);
      if (model->has_instruction() && call >= a->warmup) {
        const auto start = std::chrono::steady_clock::now();
        const Denoiser::InstructionUse use = session.run_prologue(in, /*reuse_instruction=*/false);
        recomputed_prologue_ms.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - start).count());
        instruction_ms.push_back(use.ms);
      }
      for (size_t i = 0; i < rows.size(); ++i) {
        const size_t row = (size_t(call) + i) % rows.size();
        RunOptions options;
        options.policy = rows[row];
        options.profiler = call < a->warmup ? nullptr : profiler.get();  // the timed calls only
        // Idle as a robot is between episodes: what the host does to an idle process's memory then shows in the
        // call (docs/performance.md, "The first call after a pause").
        if (call >= a->warmup && a->pause_s > 0) std::this_thread::sleep_for(std::chrono::duration<double>(a->pause_s));
        Inputs views = input_views(in);
        if (images) views.obs_latent = {}, views.images = cameras;  // the images' latent, not the generated one
        session.run(views, out.view, options);
        if (call < a->warmup) continue;
        const Outputs& o = out.view;
        Samples& s = samples[row];
        s.prologue_ms.push_back(o.prologue_ms);
        s.step_ms.insert(s.step_ms.end(), o.step_ms.begin(), o.step_ms.end());
        s.call_ms.push_back(o.call_ms);
        s.scheduler_ms.push_back(o.scheduler_ms);
        if (images) s.canvas_ms.push_back(o.canvas_ms), s.encoder_ms.push_back(o.encoder_ms);
        ++s.budgets[o.budget];
        s.evaluations += o.evaluations;
        ++s.calls;
        s.plot.push_back({o.budget, o.call_ms, o.prologue_ms, std::accumulate(o.step_ms.begin(), o.step_ms.end(), 0.0), o.scheduler_ms,
                          o.canvas_ms, o.encoder_ms});
        sequence[row].push_back(position++);
      }
    }
    if (tty) std::cerr << "\r" << std::string(60, ' ') << "\r";
    json fixed_rows = json::array(), policy_rows = json::array();
    for (size_t row = 0; row < rows.size(); ++row) {
      const Policy& policy = rows[row];
      const std::string name = policy.name();
      const Samples& s = samples[row];
      const json step = percentiles(s.step_ms), call = percentiles(s.call_ms), pro = percentiles(s.prologue_ms),
                 sched = percentiles(s.scheduler_ms);
      const double gflops = step_flops / (step["p50"].get<double>() * 1e6);
      double mean_budget = 0;
      json histogram = json::object();
      for (const auto& [k, n] : s.budgets) {
        mean_budget += double(k) * n / s.calls;
        histogram[std::to_string(k)] = n;
      }
      const double p50 = call["p50"].get<double>();
      const json canvas = images ? percentiles(s.canvas_ms) : json(nullptr), encoder = images ? percentiles(s.encoder_ms) : json(nullptr);
      std::cout << std::left << std::setw(10) << (policy.kind == Policy::Kind::fixed ? "fixed" : name) << std::setw(9)
                << (policy.kind == Policy::Kind::fixed ? std::to_string(policy.budget) : cat(std::setprecision(3), mean_budget, " avg"))
                << std::setprecision(4);
      if (images) std::cout << std::setw(11) << canvas["p50"].get<double>() << std::setw(13) << encoder["p50"].get<double>();
      std::cout << std::setw(13) << pro["p50"].get<double>() << std::setw(10) << step["p50"].get<double>()
                << std::setw(10) << step["p99"].get<double>() << std::setw(10) << p50 << std::setw(10) << call["p90"].get<double>()
                << std::setw(10) << call["p99"].get<double>() << std::setw(9) << call["p99"].get<double>() / p50 << std::setw(11)
                << sched["p50"].get<double>() << gflops << "\n";
      json j;
      if (policy.kind == Policy::Kind::fixed) {
        j = {{"budget", policy.budget}, {"evaluations", s.evaluations / s.calls}, {"prologue_ms", pro}, {"step_ms", step},
             {"call_ms", call}, {"step_gflops", gflops}, {"sequence", sequence[row]}};
      } else {
        j = {{"policy", name}, {"mean_budget", mean_budget}, {"mean_evaluations", s.evaluations / s.calls},
             {"budget_histogram", histogram}, {"scheduler_ms", sched}, {"scheduler_share", sched["p50"].get<double>() / p50},
             {"prologue_ms", pro}, {"step_ms", step}, {"call_ms", call}, {"sequence", sequence[row]}};
      }
      if (images) {  // both inside call_ms
        j["canvas_ms"] = canvas, j["encoder_ms"] = encoder;
        j["encoder_gflops"] = double(model->encoder().stats().flops) / (encoder["p50"].get<double>() * 1e6);
      }
      (policy.kind == Policy::Kind::fixed ? fixed_rows : policy_rows).push_back(std::move(j));
    }
    for (const auto& p : policy_rows)
      std::cout << p["policy"].get<std::string>() << " budgets " << p["budget_histogram"].dump() << ", scheduler "
                << 100.0 * p["scheduler_share"].get<double>() << "% of a call\n";
    json instruction = nullptr;
    if (!instruction_ms.empty()) {
      const json stage = percentiles(instruction_ms), recomputed = percentiles(recomputed_prologue_ms);
      instruction = {{"instruction_ms", stage}, {"prologue_recomputing_ms", recomputed}, {"calls", instruction_ms.size()}};
      std::cout << "instruction stage: p50 " << stage["p50"].get<double>() << " ms, run once per instruction; a prologue that "
                << "recomputes it takes p50 " << recomputed["p50"].get<double>() << " ms (the rows above kept it)\n";
    } else {
      std::cout << "instruction stage: none (nothing of this bundle's prologue depends on the instruction alone)\n";
    }
    if (!a->json_file.empty()) {
      json j = {{"isa", std::string(kernels::isa_name(model->isa()))}, {"threads", a->threads}, {"calls", a->calls},
                {"warmup", a->warmup}, {"pause_s", a->pause_s}, {"mlock", a->mlock}, {"interleaved", true}, {"budgets", fixed_rows},
                {"policies", policy_rows}, {"instruction", instruction}, {"images", nullptr}};
      if (images)
        j["images"] = {{"files", a->images}, {"canvas", {config.canvas->height, config.canvas->width}},
                       {"encoder_flops", model->encoder().stats().flops}};
      if (profiler) j["profile"] = profiler->summary();
      write_file_atomically(a->json_file, j.dump(2) + "\n");
    }
    if (profiler) {
      profiler->write_chrome_trace(a->trace);
      if (profiler->dropped()) std::cerr << "trace: " << profiler->dropped() << " events did not fit the profiler's buffer (fewer --calls or rows)\n";
    }
    if (!a->plot.empty()) {
      std::vector<PlotRow> plot_rows;
      for (size_t row = 0; row < rows.size(); ++row)
        plot_rows.push_back({rows[row].name(), rows[row].kind == Policy::Kind::fixed, samples[row].plot});
      std::string dtype(dtype_name(model->bundle().gemm_dtype()));
      std::transform(dtype.begin(), dtype.end(), dtype.begin(), [](unsigned char c) { return char(std::tolower(c)); });
      write_latency_plot(a->plot, plot_rows,
                         {.cpu = host_cpu_model(), .isa = std::string(kernels::isa_name(model->isa())), .threads = a->threads,
                          .bundle = fs::path(a->model).filename().string(), .gemm_dtype = dtype, .bundle_bytes = model->bundle().file_size(),
                          .calls = a->calls, .warmup = a->warmup, .interleaved = true, .mlock = a->mlock, .pause_s = a->pause_s,
                          .images = int(cameras.size())});
    }
    return 0;
  }};
}

}  // namespace wam
