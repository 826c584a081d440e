#include <chrono>
#include <iostream>
#include <map>
#include <optional>
#include <nlohmann/json.hpp>

#include "base/error.h"
#include "importer/safetensors.h"
#include "engine/profiler.h"
#include "runtime/engine_runner.h"
#include "runtime/reference_runner.h"
#include "runtime/text_cache.h"
#include "tools/camera_files.h"
#include "tools/commands.h"
#include "tools/isa_flag.h"

namespace wam {

Command add_run_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("run", "denoise one action chunk: a .wamb bundle on the engine, an export on the reference executor");
  struct Args {
    std::string model, output, policy = "default", isa, trace, instruction, text_cache;
    std::vector<std::string> inputs, images;
    uint64_t seed = 0;
    int threads = ThreadPool::default_threads();
    double deadline_ms = 0;
    bool json = false, teacher = false, reference = false, allow_nonfinite = false, mlock = false;
  };
  auto a = std::make_shared<Args>();
  cmd->add_option("model", a->model, "bundle (.wamb) or export directory")->required();
  cmd->add_option("--inputs", a->inputs,
                  "input tensors (.safetensors); may be given more than once (e.g. text, then the observation), a name in "
                  "two files is an error; missing ones are generated from --seed");
  cmd->add_option("--images", a->images, "camera images (PNG or JPEG), one per camera in the order of observation.canvas.cameras "
                                         "(comma-separated or repeated): encoded to obs_latent (a bundle converted with --vae)")
      ->delimiter(',');
  cmd->add_option("-o,--output", a->output, "output file (.safetensors)")->required();
  CLI::Option* instruction_flag = cmd->add_option("--instruction", a->instruction,
                  "the task in words, formatted into the model's context.prompt_template; its text embeddings come from "
                  "--text-cache (instead of text / text_mask in --inputs)");
  CLI::Option* text_cache_flag = cmd->add_option("--text-cache", a->text_cache,
                  "directory of text-cache entries (scripts/embed-instructions, scripts/import-fastwam text --into)");
  cmd->add_option("--policy", a->policy,
                  "default | adaptive | fixed:K | gate (default: the model's own, adaptive, or fixed:K with its largest budget "
                  "for a model without a scheduler)")
      ->default_val("default");
  cmd->add_option("--deadline-ms", a->deadline_ms, "run only budgets whose measured latency fits this many milliseconds");
  cmd->add_flag("--allow-nonfinite", a->allow_nonfinite, "pass NaN / Inf / huge inputs through instead of rejecting them");
  cmd->add_option("--seed", a->seed, "seed for inputs not given")->default_val(0);
  cmd->add_flag("--teacher", a->teacher, "run the base model without adapters and interval branch (export, reference)");
  cmd->add_flag("--reference", a->reference, "run on the reference executor (needs an export directory)");
  cmd->add_option("--threads", a->threads, "threads of the engine's pool (default: the machine's cores)");
  cmd->add_option("--isa", a->isa, "force a kernel ISA: portable | avx2 | avx512 | avx512bf16 | amx (default: the best, or WAM_ISA)");
  cmd->add_flag("--mlock", a->mlock, "lock the bundle's weights in memory (mlock) so they cannot be paged out");
  cmd->add_flag("--json", a->json, "print a JSON summary");
  cmd->add_option("--trace", a->trace, "profile the call (engine): write a Chrome trace JSON (Perfetto, chrome://tracing) here");
  return {cmd, [a, instruction_flag, text_cache_flag] {
    namespace fs = std::filesystem;
    if (fs::exists(a->output) && fs::is_directory(a->output)) fail(a->output, ": is a directory");
    // Before the model loads (a bundle can take seconds): the two flags of the text cache come together.
    if (instruction_flag->count() && !text_cache_flag->count())
      fail("--instruction: needs --text-cache DIR, the directory of the instructions' text embeddings");
    if (text_cache_flag->count() && !instruction_flag->count()) fail("--text-cache: needs --instruction \"TASK\", the instruction to look up");
    const auto start = std::chrono::steady_clock::now();
    const bool bundle = fs::is_regular_file(a->model);
    if (bundle && (a->reference || a->teacher))
      fail(a->model, ": --reference and --teacher run the reference executor, which needs the export directory");
    if (!bundle && !fs::is_directory(a->model)) fail(a->model, ": no such bundle or export directory");
    if (!bundle) refuse_uncompiled_family(a->model);
    const std::optional<kernels::Isa> isa = parse_isa_flag(a->isa);
    std::unique_ptr<Export> model;
    std::shared_ptr<const EngineModel> engine;
    if (a->mlock && !bundle) fail("--mlock: locks a bundle's weights; ", a->model, " is an export directory");
    if (bundle) engine = EngineModel::load(a->model, EngineOptions{isa, a->threads, true, a->mlock});
    else model = std::make_unique<Export>(load_export(a->model));
    const ModelConfig& config = bundle ? engine->config() : model->config;
    RunOptions options;
    options.policy = with_context("--policy", [&] { return Policy::parse(a->policy); });
    options.deadline_ms = a->deadline_ms;
    options.allow_nonfinite = a->allow_nonfinite;
    TensorMap given;
    std::map<std::string, std::string> given_by;  // tensor -> the file it came from
    for (const std::string& path : a->inputs) {
      const SafetensorsFile file = SafetensorsFile::open(path);  // its tensors keep the mapping alive
      // A previous run's output file holds its inputs and its outputs; docs/run-io.md promises that
      // `--inputs OUT.safetensors` reproduces the run, so the outputs are skipped (they were rejected as
      // unknown inputs before). Any other unknown name is still an error (complete_inputs).
      for (const auto& e : file.entries()) {
        if (is_run_output(e.name)) continue;
        if (auto it = given_by.find(e.name); it != given_by.end())
          fail(path, ": tensor '", e.name, "' is also in ", it->second, " (--inputs files must not overlap)");
        given[e.name] = file.tensor(e.name);
        given_by[e.name] = path;
      }
    }
    // Images: the call encodes them to obs_latent; the output file keeps that latent (and the canvas), so
    // `--inputs OUT` replays the call without them.
    CameraFiles files;
    std::vector<CameraImage> cameras;
    if (!a->images.empty()) {
      if (!bundle) fail("--images: encoding camera images needs a bundle converted with --vae; ", a->model, " is an export directory");
      engine->encoder();  // names --vae when the bundle has none
      if (given.count("obs_latent"))
        fail("--images: obs_latent is also given (in ", given_by.at("obs_latent"), "); give the images or the latent, not both");
      files = read_camera_files(a->images);
      cameras = files.cameras();
    }
    // --instruction: the instruction's text from the cache, as if given in --inputs (and written to the output
    // with the generated inputs, so that `--inputs OUT` replays the call).
    std::optional<TextCacheEntry> cached_text;
    if (instruction_flag->count()) {
      for (const char* name : {"text", "text_mask"})
        if (auto it = given_by.find(name); it != given_by.end())
          fail(it->second, ": tensor '", name, "' and --instruction both give the instruction's text; leave one out");
      model_prompt(config, a->instruction);  // its errors name --instruction, the cache's --text-cache
      cached_text = with_context("--text-cache", [&] { return read_text_cache(config, a->instruction, a->text_cache); });
      given["text"] = cached_text->text;
      given["text_mask"] = cached_text->text_mask;
    }
    std::string inputs_label;
    for (const std::string& path : a->inputs) inputs_label += (inputs_label.empty() ? "" : ", ") + path;
    TensorMap generated;
    const CallInputs inputs = with_context(a->inputs.empty() ? "inputs" : inputs_label,
                                           [&] { return complete_inputs(config, given, a->seed, generated, options.policy.kind == Policy::Kind::gate); });
    const auto loaded = std::chrono::steady_clock::now();
    CallOutputs result(config);
    Tensor canvas, encoded;
    if (!cameras.empty()) {
      // complete_inputs generated a latent; the images' replaces it.
      generated.erase("obs_latent");
      canvas = Tensor::zeros(DType::U8, {config.canvas->height, config.canvas->width, 3});
      encoded = Tensor::zeros(DType::F32, inputs.obs_latent.shape());
      result.view.canvas = {canvas.mutable_data_as<uint8_t>(), size_t(canvas.numel())};
      result.view.obs_latent = {encoded.mutable_data_as<float>(), size_t(encoded.numel())};
    }
    std::unique_ptr<Profiler> profiler;
    if (!a->trace.empty()) {
      if (!bundle) fail("--trace: profiles the engine; ", a->model, " is an export directory (convert it to a bundle)");
      profiler = std::make_unique<Profiler>();
      options.profiler = profiler.get();
    }
    Inputs views = input_views(inputs);
    if (!cameras.empty()) views.obs_latent = {}, views.images = cameras;
    if (bundle) EngineSession(engine).run(views, result.view, options);
    else ReferenceRunner(*model, a->teacher).run(input_views(inputs), result.view, options);
    const auto done = std::chrono::steady_clock::now();
    const Outputs& r = result.view;
    const std::string executor = bundle ? cat("engine (", kernels::isa_name(engine->isa()), ", ", a->threads, " threads)") : "reference";

    std::vector<std::pair<std::string, Tensor>> out = result.tensors();
    if (!cameras.empty()) out.emplace_back("canvas", canvas), out.emplace_back("obs_latent", encoded);
    for (const auto& [name, t] : generated) out.emplace_back(name, t);  // so the run can be reproduced
    std::map<std::string, std::string> metadata = {{"policy", r.policy.name()}, {"executor", executor}, {"seed", std::to_string(a->seed)}};
    if (cached_text) {
      out.emplace_back("text", cached_text->text);
      out.emplace_back("text_mask", cached_text->text_mask);
      metadata["prompt"] = cached_text->prompt;
      metadata["text_cache_entry"] = cached_text->path.filename().string();
    }
    write_safetensors(a->output, out, metadata);

    if (profiler) profiler->write_chrome_trace(a->trace);
    const double load_ms = std::chrono::duration<double, std::milli>(loaded - start).count();
    const double call_ms = std::chrono::duration<double, std::milli>(done - loaded).count();
    if (a->json) {
      nlohmann::json j = {{"output", a->output}, {"policy", r.policy.name()}, {"budget", r.budget},
                          {"requested_budget", r.requested_budget}, {"deadline_lowered", r.deadline_lowered},
                          {"evaluations", r.evaluations}, {"executor", executor}, {"teacher", a->teacher},
                          {"risk", result.risk.to_f32()}, {"load_ms", load_ms}, {"call_ms", call_ms},
                          {"prologue_ms", r.prologue_ms}, {"instruction_ms", r.instruction_ms}, {"scheduler_ms", r.scheduler_ms},
                          {"canvas_ms", r.canvas_ms}, {"encoder_ms", r.encoder_ms},
                          {"step_ms", r.step_ms}};
      for (const auto& [name, t] : generated) j["generated_inputs"].push_back(name);
      if (cached_text)
        j["instruction"] = {{"prompt", cached_text->prompt}, {"entry", cached_text->path.string()}, {"real_tokens", cached_text->real_tokens}};
      if (profiler) j["profile"] = profiler->summary();
      std::cout << j.dump(2) << "\n";
    } else {
      std::cout << r.policy.name() << ": budget " << r.budget << ", " << r.evaluations << " denoiser evaluations (" << executor
                << ") in " << call_ms << " ms";
      if (r.deadline_lowered) std::cout << " (the deadline lowered it from " << r.requested_budget << ")";
      std::string names;
      for (const auto& item : out) names += (names.empty() ? "" : ", ") + item.first;
      std::cout << "; wrote " << names;
      if (!generated.empty()) std::cout << " (generated inputs among them)";
      if (cached_text) std::cout << " (the instruction's text and text_mask among them)";
      std::cout << " to " << a->output << "\n";
    }
    return 0;
  }};
}

}  // namespace wam
