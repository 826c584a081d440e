// `wam label MODEL --data DIR -o LABELS [--shard i/n] [--reference-steps N]` and `wam label merge SHARDS... -o
// LABELS`: the scheduler's offline labels (runtime/labels.h) of a folder of samples, into a label file
// (runtime/label_file.h; docs/labels.md).
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <iostream>
#include <nlohmann/json.hpp>
#include <optional>

#include "base/error.h"
#include "runtime/engine_runner.h"
#include "runtime/label_file.h"
#include "runtime/labels.h"
#include "tools/commands.h"
#include "tools/isa_flag.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using Clock = std::chrono::steady_clock;

double seconds_since(Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); }

std::string duration_text(double s) {
  if (s < 60) return cat(int(std::lround(s)), " s");
  if (s < 3600) return cat(int(s) / 60, " min ", int(s) % 60, " s");
  return cat(int(s) / 3600, " h ", (int(s) % 3600) / 60, " min");
}

bool all_finite(const SampleLabels& l) {
  auto ok = [](const std::vector<double>& v) { return std::all_of(v.begin(), v.end(), [](double x) { return std::isfinite(x); }); };
  for (const std::vector<float>& f : l.features)
    if (!std::all_of(f.begin(), f.end(), [](float x) { return std::isfinite(x); })) return false;
  return ok(l.kappa_dir) && ok(l.kappa_rel) && ok(l.benefit);
}

}  // namespace

Command add_label_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("label", "the scheduler's offline labels (risk, benefit, features) of a folder of samples; "
                                          "`wam label merge` joins shards");
  cmd->require_subcommand(0, 1);
  struct Args {
    std::string model, data, output, shard = "0/1", isa;
    std::vector<std::string> shards;
    std::string merge_output;
    int reference_steps = 50, threads = ThreadPool::default_threads();
    uint64_t seed = 0;
    bool force = false, json = false, merge_force = false;
  };
  auto a = std::make_shared<Args>();
  cmd->add_option("model", a->model, "bundle converted with --keep-lora (the engine), or an export directory (the reference executor)");
  cmd->add_option("--data", a->data, "folder of samples: wam run input or output files (.safetensors) with text, state and obs_latent");
  cmd->add_option("-o,--output", a->output, "label file to write (.safetensors)");
  cmd->add_option("--shard", a->shard, "label only shard i of n (0 <= i < n) of the samples; `wam label merge` joins the n files")
      ->default_val("0/1");
  cmd->add_option("--reference-steps", a->reference_steps, "Euler steps of the teacher's reference solver, 1 to 0 on the model's schedule")
      ->default_val(50);
  cmd->add_option("--seed", a->seed, "seed of the noise of samples that have none (with the file's name)")->default_val(0);
  cmd->add_option("--threads", a->threads, "threads of the engine's pool (default: the machine's cores)");
  cmd->add_option("--isa", a->isa, "force a kernel ISA: portable | avx2 | avx512 | avx512bf16 | amx (default: the best, or WAM_ISA)");
  cmd->add_flag("--force", a->force, "overwrite an existing label file");
  cmd->add_flag("--json", a->json, "print a JSON summary");

  auto* merge = cmd->add_subcommand("merge", "join the label files of all n shards of one run into the file of the unsharded run");
  merge->add_option("shards", a->shards, "the shards' label files, in any order")->required();
  merge->add_option("-o,--output", a->merge_output, "label file to write")->required();
  merge->add_flag("--force", a->merge_force, "overwrite an existing label file");

  return {cmd, [a, merge] {
    if (merge->parsed()) {
      if (fs::exists(a->merge_output) && !a->merge_force) fail(a->merge_output, ": exists; refusing to overwrite it (use --force)");
      const LabelTable merged = merge_label_files(std::vector<fs::path>(a->shards.begin(), a->shards.end()));
      write_label_file(a->merge_output, merged, a->merge_force);
      std::cout << "merged " << a->shards.size() << " shards: " << merged.rows << " samples to " << a->merge_output << "\n";
      return 0;
    }
    if (a->model.empty()) fail("label: MODEL is required (or `wam label merge SHARDS... -o LABELS`)");
    if (a->data.empty()) fail("label: --data DIR is required (a folder of wam run input files)");
    if (a->output.empty()) fail("label: -o LABELS is required");
    const Shard shard = parse_shard(a->shard);
    const std::optional<kernels::Isa> isa = parse_isa_flag(a->isa);
    // Before the model loads and is hashed (seconds on base): the output, and the samples.
    if (fs::is_directory(a->output)) fail(a->output, ": is a directory");
    if (!fs::is_directory(fs::absolute(a->output).parent_path())) fail(a->output, ": its directory does not exist");
    if (fs::exists(a->output) && !a->force) fail(a->output, ": exists; refusing to overwrite it (use --force)");
    std::vector<std::string> samples = list_label_samples(a->data);
    const auto start = Clock::now();
    const bool bundle = fs::is_regular_file(a->model);
    if (!bundle && !fs::is_directory(a->model)) fail(a->model, ": no such bundle or export directory");
    std::unique_ptr<Export> model_export;
    std::shared_ptr<const EngineModel> engine;
    LabelModel model;
    if (bundle) {
      engine = EngineModel::load(a->model, EngineOptions{isa, a->threads, true, false});
      model = with_context(a->model, [&] { return engine_label_model(engine); });
    } else {
      model_export = std::make_unique<Export>(load_export(a->model));
      model = reference_label_model(*model_export);
    }
    LabelOptions options;
    options.reference_steps = a->reference_steps;
    Labeller labeller(*model.student, *model.teacher, options);
    const ModelConfig& config = model.student->config();
    const LabelRun run = make_label_run(a->model, config, labeller, options, a->seed, std::move(samples));
    const auto [begin, end] = shard_range(shard, int64_t(run.samples.size()));
    const fs::path partial = label_partial_dir(a->output);
    const LabelTable resumed = read_label_records(partial, run, shard);
    std::vector<bool> done(size_t(end - begin), false);
    for (int64_t id : resumed.sample_ids()) done[size_t(id - begin)] = true;
    const int64_t total = end - begin, skipped = resumed.rows;
    const std::string executor = bundle ? cat("engine (", kernels::isa_name(engine->isa()), ", ", a->threads, " threads)") : "reference";
    const std::string where = shard.count > 1 ? cat(" of shard ", shard.name()) : std::string();
    if (skipped) std::cerr << "label: resuming from " << partial.string() << ": " << skipped << " of " << total << " samples" << where << " done\n";

    const bool tty = isatty(STDERR_FILENO);  // a live progress line on a terminal, a line every 10 s otherwise
    const auto labelling = Clock::now();
    auto last_line = labelling;
    int64_t labelled = 0, student = 0, teacher = 0;
    for (int64_t id = begin; id < end; ++id) {
      if (done[size_t(id - begin)]) continue;
      const fs::path file = fs::path(a->data) / run.samples[size_t(id)];
      const CallInputs inputs = read_label_sample(config, file, a->seed);
      const SampleLabels labels = labeller.label(inputs);
      if (!all_finite(labels)) fail(file.string(), ": its labels are not finite (the model's velocities overflow on this sample)");
      LabelTable one = empty_label_table(run, shard);
      append_label_row(one, id, labels, inputs.noise);
      write_label_record(partial, one);
      ++labelled;
      student += labels.student_evaluations;
      teacher += labels.teacher_evaluations;
      const double each = seconds_since(labelling) / double(labelled);
      const int64_t finished = skipped + labelled;
      const std::string line = cat("label: ", finished, "/", total, " samples", where, skipped ? cat(" (", skipped, " resumed)") : "", ", ",
                                   each < 10 ? cat(std::lround(each * 1000), " ms") : duration_text(each), " each, ",
                                   duration_text(each * double(total - finished)), " left");
      if (tty) {
        std::cerr << "\r" << line << "   " << std::flush;
      } else if (labelled == 1 || finished == total || seconds_since(last_line) >= 10) {
        std::cerr << line << "\n";
        last_line = Clock::now();
      }
    }
    if (tty && labelled) std::cerr << "\n";
    const LabelTable table = read_label_records(partial, run, shard);
    if (table.rows != total) fail(partial.string(), ": holds ", table.rows, " of the ", total, " samples after the run (was it changed meanwhile?)");
    write_label_file(a->output, table, a->force);
    fs::remove_all(partial);
    const double seconds = seconds_since(start), label_seconds = seconds_since(labelling);
    const double rate = labelled ? double(labelled) / label_seconds : 0.0;
    if (a->json) {
      nlohmann::json j = {{"output", a->output}, {"samples", total}, {"labelled", labelled}, {"resumed", skipped},
                          {"shard", shard.name()}, {"data_set", run.samples.size()}, {"executor", executor},
                          {"reference_steps", options.reference_steps}, {"seconds", seconds},
                          {"samples_per_second", rate},
                          {"student_evaluations", student}, {"teacher_evaluations", teacher}};
      std::cout << j.dump(2) << "\n";
    } else {
      std::cout << "labelled " << labelled << " samples" << where << (skipped ? cat(" (", skipped, " more resumed)") : "") << " on the "
                << executor << " in " << duration_text(seconds);
      if (labelled) std::cout << " (" << rate << " samples/s; " << student / labelled << " student and " << teacher / labelled
                              << " teacher evaluations each)";
      std::cout << "; wrote " << total << " rows to " << a->output << "\n";
    }
    return 0;
  }};
}

}  // namespace wam
