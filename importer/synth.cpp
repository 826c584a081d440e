#include "importer/synth.h"

#include <cmath>
#include <cstring>
#include <nlohmann/json.hpp>
#include <regex>
#include <set>

#include "base/atomic_file.h"
#include "base/error.h"
#include "base/random.h"
#include "graph/builders/fastwam.h"
#include "importer/config.h"
#include "importer/export.h"
#include "importer/prompt_template.h"
#include "importer/safetensors.h"
#include "importer/synth_writer.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;

bool ends_with(const std::string& s, const std::string& suffix) {
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}

using synth::Init;
using synth::Spec;
using synth::with_std;

// How a tensor is initialized, from its name and shape (docs/synth.md). Values are offset + spread * u.
Init init_for(const std::string& name, const Shape& shape, const ModelConfig& c, int64_t rank) {
  if (ends_with(name, ".bias") || ends_with(name, "_bias")) return with_std(0.02);
  if (ends_with(name, "norm_q.weight") || ends_with(name, "norm_k.weight") || name.find("norm") != std::string::npos)
    return Init{1.0f, 0.1f};
  if (ends_with(name, "modulation")) return with_std(1.0 / std::sqrt(double(shape.back())));
  if (ends_with(name, "lora_B.weight")) return with_std(0.2 / std::sqrt(double(rank)));
  if (ends_with(name, "group_embedding") || ends_with(name, "risk_query") || ends_with(name, "budget_queries")) return with_std(1.0);
  const double fan_in = double(numel(shape) / shape[0]);
  double std = 1.0 / std::sqrt(fan_in);
  // Residual branches are damped by depth so the residual stream stays of order 1 through every layer.
  if (name.rfind("mixtures.", 0) == 0 && (ends_with(name, "attn.o.weight") || ends_with(name, "ffn.2.weight")))
    std /= std::sqrt(2.0 * double(c.action.num_layers));
  return with_std(std);
}

void write_text(const fs::path& path, const std::string& text) { write_file_atomically(path, text); }

}  // namespace

std::vector<std::string> synth_presets() { return {"tiny", "small", "base", "full"}; }

std::vector<std::string> synth_tasks() { return {"robotwin", "libero"}; }

namespace {

void check_task(const std::string& task) {
  if (task != "robotwin" && task != "libero") fail("unknown task '", task, "' (expected robotwin or libero)");
}

}  // namespace

std::vector<std::vector<int>> task_gate_arms(const std::string& task) {
  check_task(task);
  if (task == "libero") return {{0, 1, 2, 3, 4, 5}};  // delta eef pose (6), then the gripper at 6
  return robotwin_gate_arms();
}

std::string synth_lora_targets() {
  // PEFT's regex form (matched against the whole module path): the action expert's attention, FFN and
  // time-conditioning projections. A suffix list would also select the video expert's.
  return R"(mixtures\.action\.(blocks\.\d+\.((self_attn|cross_attn)\.(q|k|v|o)|ffn\.(0|2))|time_embedding\.(0|2)|time_projection\.1))";
}

CanvasConfig task_canvas(const std::string& task, int64_t latent_h, int64_t latent_w) {
  check_task(task);
  CanvasConfig canvas;
  canvas.height = 16 * latent_h, canvas.width = 16 * latent_w;
  const int64_t half = canvas.width / 2;
  if (task == "libero") {
    // eval_libero_single.py: each frame rotated (get_libero_image), _center_crop_resize'd, [agentview | wrist].
    canvas.cameras = {{"agentview", CanvasFit::kCover, canvas.height, half, 0, 0, true},
                      {"wrist", CanvasFit::kCover, canvas.height, canvas.width - half, 0, half, true}};
  } else {
    // deploy_policy.py _build_robotwin_image_tensor: [head ; left | right], each resized to its tile.
    const int64_t head = 16 * ((canvas.height + 12) / 24);  // 2/3 of the height, to 16 pixels: 256 of 384
    canvas.cameras = {{"head", CanvasFit::kStretch, head, canvas.width, 0, 0, false},
                      {"left", CanvasFit::kStretch, canvas.height - head, half, head, 0, false},
                      {"right", CanvasFit::kStretch, canvas.height - head, canvas.width - half, head, half, false}};
  }
  return canvas;
}

ModelConfig preset_config(const std::string& preset, const std::string& task) {
  check_task(task);
  ModelConfig c;
  c.family = "fastwam";
  auto expert = [](ExpertConfig& e, int64_t hidden, int64_t ffn, int64_t heads, int64_t head_dim, int64_t layers,
                   int64_t text_dim, int64_t freq_dim) {
    e.hidden_dim = hidden, e.ffn_dim = ffn, e.num_heads = heads, e.head_dim = head_dim, e.num_layers = layers;
    e.text_dim = text_dim, e.freq_dim = freq_dim, e.eps = 1e-6;
  };
  c.action.action_dim = 14;
  c.proprio_dim = 14;
  c.shift = 5.0;
  c.prompt_template = kFastWamPromptTemplate;  // upstream's, so that `wam run --instruction` formats as FastWAM does
  c.interval_gate = 0.5;
  for (int k = 1; k <= 10; ++k) c.budgets.push_back(k);
  c.scheduler.modalities = {"action"};
  c.thresholds["action"] = {0.55, 0.75};
  if (preset == "tiny") {
    expert(c.video, 48, 96, 2, 12, 2, 32, 16);
    expert(c.action, 32, 64, 2, 12, 2, 32, 16);
    c.action.horizon = 8, c.text_len = 8, c.video.in_dim = 8, c.latent_h = 4, c.latent_w = 6;
    c.scheduler = {16, 4, 2, 32, {"action"}};
  } else if (preset == "small") {
    expert(c.video, 128, 512, 4, 32, 4, 256, 64);
    expert(c.action, 128, 512, 4, 32, 4, 256, 64);
    c.action.horizon = 32, c.text_len = 32, c.video.in_dim = 16, c.latent_h = 8, c.latent_w = 10;
    c.scheduler = {64, 4, 4, 256, {"action"}};
  } else if (preset == "base" || preset == "full") {
    // The real ActionDiT; the video expert at hidden 1024 (base) or FastWAM's real 3072 / 14336 (full).
    if (preset == "base") expert(c.video, 1024, 4096, 24, 128, 30, 4096, 256);
    else expert(c.video, 3072, 14336, 24, 128, 30, 4096, 256);
    expert(c.action, 1024, 4096, 24, 128, 30, 4096, 256);
    c.action.horizon = 32, c.text_len = 128, c.video.in_dim = 48, c.latent_h = 24, c.latent_w = 20;
    c.scheduler = {256, 4, 8, 1024, {"action"}};
  } else {
    fail("unknown preset '", preset, "' (expected tiny, small, base or full)");
  }
  c.video.out_dim = c.video.in_dim;
  if (task == "libero") {
    // FastWAM's libero_uncond_2cam224 layout: delta eef pose + gripper, eef pose + gripper qpos, and the
    // 224 x 448 two-camera canvas's latent. Widths, depths and everything else stay the preset's.
    c.action.action_dim = 7;
    c.proprio_dim = 8;
    c.latent_h = 14, c.latent_w = 28;
  }
  c.canvas = task_canvas(task, c.latent_h, c.latent_w);
  // The Wan2.2 VAE's latent statistics (upstream WanVideoVAE38.__init__), cycled to in_dim channels: the
  // 48-channel presets have the release's own. Not drawn from the seed, so the weights stay as they were.
  static constexpr float kMean[48] = {-0.2289, -0.0052, -0.1323, -0.2339, -0.2799, 0.0174, 0.1838, 0.1557, -0.1382, 0.0542, 0.2813, 0.0891,
                                      0.1570, -0.0098, 0.0375, -0.1825, -0.2246, -0.1207, -0.0698, 0.5109, 0.2665, -0.2108, -0.2158, 0.2502,
                                      -0.2055, -0.0322, 0.1109, 0.1567, -0.0729, 0.0899, -0.2799, -0.1230, -0.0313, -0.1649, 0.0117, 0.0723,
                                      -0.2839, -0.2083, -0.0520, 0.3748, 0.0152, 0.1957, 0.1433, -0.2944, 0.3573, -0.0548, -0.1681, -0.0667};
  static constexpr float kStd[48] = {0.4765, 1.0364, 0.4514, 1.1677, 0.5313, 0.4990, 0.4818, 0.5013, 0.8158, 1.0344, 0.5894, 1.0901,
                                     0.6885, 0.6165, 0.8454, 0.4978, 0.5759, 0.3523, 0.7135, 0.6804, 0.5833, 1.4146, 0.8986, 0.5659,
                                     0.7069, 0.5338, 0.4889, 0.4917, 0.4069, 0.4999, 0.6866, 0.4093, 0.5709, 0.6065, 0.6415, 0.4944,
                                     0.5726, 1.2042, 0.5458, 1.6887, 0.3971, 1.0600, 0.3943, 0.5537, 0.5444, 0.4089, 0.7468, 0.7744};
  c.encoder = "wan2.2-vae";
  for (int64_t i = 0; i < c.video.in_dim; ++i) c.latent_mean.push_back(kMean[i % 48]), c.latent_std.push_back(kStd[i % 48]);
  return c;
}

void synthesize_export(const fs::path& dir, const SynthOptions& o, const std::function<void(const std::string&)>& progress) {
  if (o.family != "fastwam" && o.family != "motus") fail("--family: expected fastwam or motus, got '", o.family, "'");
  if (o.dtype != DType::F32 && o.dtype != DType::BF16) fail("--dtype: expected f32 or bf16");
  if (o.shards < 1 || o.shards > 99) fail("--shards: expected 1..99, got ", o.shards);
  if (fs::exists(dir) && !(fs::is_directory(dir) && fs::is_empty(dir)))
    fail(dir.string(), ": exists and is not an empty directory; refusing to overwrite it");
  if (o.family == "motus") return synthesize_motus_export(dir, o, progress);
  ModelConfig c = preset_config(o.preset, o.task);
  const int64_t rank = o.lora_rank > 0 ? o.lora_rank : (o.preset == "tiny" ? 4 : o.preset == "small" ? 16 : 128);
  if (o.lora_rank == 0 || o.lora_rank < -1) fail("--lora-rank: expected a positive integer, got ", o.lora_rank);
  if (o.teacher_only && o.lora_rank != -1) fail("--lora-rank: a teacher-only export has no adapter");
  const double alpha = double(rank) / 2.0;  // scale 0.5, so a wrong scale shows in the goldens

  // Which projections carry adapters: the targets inside the action expert.
  const std::regex targets(synth_lora_targets());
  const ModelGraphs base = build_fastwam(c, FastWamOptions{{}, true});
  LoraMap lora;
  for (const Graph* g : {&base.prologue, &base.step})
    for (ValueId id : g->weights()) {
      const std::string& name = g->value(id).name;
      if (name.rfind("mixtures.action.", 0) != 0 || !ends_with(name, ".weight") || name.find("interval_embedding") != std::string::npos) continue;
      const std::string module = name.substr(0, name.size() - 7);
      if (std::regex_match(module, targets)) lora[module] = LoraSpec{rank, alpha / double(rank), false};
    }
  const ModelGraphs adapted = build_fastwam(c, FastWamOptions{lora, true});

  std::vector<Spec> base_specs, adapter_specs, scheduler_specs;
  std::set<std::string> seen;
  for (const Graph* g : {&adapted.prologue, &adapted.step})
    for (ValueId id : g->weights()) {
      const Value& v = g->value(id);
      if (!seen.insert(v.name).second) continue;
      const bool in_adapter = v.name.find(".lora_") != std::string::npos || v.name.find("interval_embedding") != std::string::npos;
      (in_adapter ? adapter_specs : base_specs)
          .push_back({in_adapter ? "base_model.model." + v.name : v.name, v.name, v.shape, init_for(v.name, v.shape, c, rank), {}});
    }
  for (ValueId id : adapted.scheduler.weights()) {
    const Value& v = adapted.scheduler.value(id);
    const std::string key = "scheduler." + v.name;
    scheduler_specs.push_back({v.name, key, v.shape, init_for(key, v.shape, c, rank), {}});
  }

  if (o.teacher_only) {  // the same base weights; nothing of AnyStep
    c.has_interval = c.has_scheduler = false;
    c.scheduler = {};
    c.thresholds.clear();
    fs::create_directories(dir);
  } else {
    fs::create_directories(dir / "adapter");
  }
  auto say = [&](const std::string& line) { if (progress) progress(line); };
  {
    json j = json::parse(config_to_json(c));
    j["synth"] = {{"preset", o.preset}, {"task", o.task}, {"seed", o.seed}};
    if (o.teacher_only) j["synth"]["teacher_only"] = true;
    else j["synth"]["lora_rank"] = rank;
    write_text(dir / "config.json", j.dump(2) + "\n");
  }
  say(cat("config.json: fastwam preset ", o.preset, ", task ", o.task, " (seed ", o.seed, ")"));
  synth::write_base_weights(dir, base_specs, o.dtype, o.seed, o.shards, progress);

  if (o.teacher_only) {
    say("teacher-only: no adapter/, no scheduler.safetensors");
  } else {
    json adapter_config = {{"peft_type", "LORA"}, {"r", rank}, {"lora_alpha", alpha}, {"use_rslora", false},
                           {"target_modules", synth_lora_targets()}, {"modules_to_save", {"interval_embedding"}},
                           {"bias", "none"}, {"lora_dropout", 0.0}};
    write_text(dir / "adapter" / "adapter_config.json", adapter_config.dump(2) + "\n");
    synth::write_specs(dir / "adapter" / "adapter_model.safetensors", adapter_specs, o.dtype, o.seed, progress);
    say(cat("adapter/: LoRA rank ", rank, " on ", lora.size(), " projections + interval_embedding"));
    synth::write_specs(dir / "scheduler.safetensors", scheduler_specs, DType::F32, o.seed, progress);
    say(cat("scheduler.safetensors: ", scheduler_specs.size(), " tensors"));
  }

  const size_t P = size_t(c.proprio_dim), A = size_t(c.action.action_dim);
  const bool min_max = o.task == "libero";
  // z-score (robotwin): the streams are the mean and std. min/max (libero's processor): they are a range's center
  // m and half-range h, min = m - h, max = m + h, in the engine's form (fastwam-release.md 4.3):
  // mean = (max + min) / 2, std = (max - min) / 2 - 1e-8 (every range here is >= 1, so no degenerate dim).
  auto group = [&](const std::string& name, size_t size) {
    std::vector<double> mean = synth::random_vector(o.seed, "stats." + name + ".mean", size, 0.0, 1.0);
    std::vector<double> sd = synth::random_vector(o.seed, "stats." + name + ".std", size, 1.0, 0.5);
    if (min_max)
      for (size_t i = 0; i < size; ++i) {
        const double lo = mean[i] - sd[i], hi = mean[i] + sd[i];
        mean[i] = (hi + lo) / 2, sd[i] = (hi - lo) / 2 - 1e-8;
      }
    return json{{"mean", mean}, {"std", sd}};
  };
  json stats = {{"state", group("state", P)}, {"action", group("action", A)}};
  // The gate baseline's frozen ECDFs: 256 uniform samples each over the range the metric mostly takes
  // (docs/export-format.md, stats.json), so a synthesized export can run the gate policy.
  constexpr size_t kGateSamples = 256;
  stats["gate"] = {{"coordination", synth::random_vector(o.seed, "stats.gate.coordination", kGateSamples, 0.75, 0.75)},
                   {"visual", synth::random_vector(o.seed, "stats.gate.visual", kGateSamples, 0.5, 0.5)},
                   {"combined", synth::random_vector(o.seed, "stats.gate.combined", kGateSamples, 0.5, 0.5)},
                   {"arms", task_gate_arms(o.task)}, {"max_budget", 10}, {"gamma", 1.6965}};
  write_text(dir / "stats.json", stats.dump(2) + "\n");
  say(cat("stats.json: ", min_max ? "min/max" : "z-score", " statistics for state and action, the gate's ECDF samples"));
}

}  // namespace wam
