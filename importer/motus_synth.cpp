// `wam synth --family motus` (importer/synth.h; docs/synth.md "motus").
#include <cmath>
#include <nlohmann/json.hpp>
#include <set>

#include "base/atomic_file.h"
#include "base/error.h"
#include "graph/builders/motus.h"
#include "importer/config.h"
#include "importer/synth.h"
#include "importer/synth_writer.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using synth::Init;
using synth::with_std;

bool ends_with(const std::string& s, const std::string& suffix) {
  return s.size() >= suffix.size() && s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}

// upstream's get_1d_sincos_pos_embed_from_grid(D, arange(rows)) as the checkpoint holds it, [1, rows, D]:
// [sin(p w_i) ; cos(p w_i)], w_i = 10000^(-i/(D/2)), computed in float64 and rounded to float32.
std::vector<float> sincos_table(int64_t rows, int64_t dim) {
  std::vector<float> table(size_t(rows * dim));
  const int64_t half = dim / 2;
  for (int64_t p = 0; p < rows; ++p)
    for (int64_t i = 0; i < half; ++i) {
      const double w = 1.0 / std::pow(10000.0, double(i) / (double(dim) / 2.0));
      table[size_t(p * dim + i)] = float(std::sin(double(p) * w));
      table[size_t(p * dim + half + i)] = float(std::cos(double(p) * w));
    }
  return table;
}

// Values of order 1 through every layer, as for fastwam (docs/synth.md), with motus's own shapes.
Init init_for(const std::string& name, const Shape& shape, const ModelConfig& c) {
  if (ends_with(name, ".bias")) return with_std(0.02);
  if (name.find("norm") != std::string::npos) return Init{1.0f, 0.1f};  // norm3 and the q/k RMSNorm weights
  if (ends_with(name, "modulation")) return with_std(1.0 / std::sqrt(double(shape.back())));
  if (ends_with(name, ".registers")) return with_std(0.02);  // upstream's normal(std=0.02)
  // Einsum q/k/v [3, N, C, d]: each output sums over C inputs.
  double std = ends_with(name, "_qkv") ? 1.0 / std::sqrt(double(shape[2])) : 1.0 / std::sqrt(double(numel(shape) / shape[0]));
  if (ends_with(name, "attn.o.weight") || ends_with(name, "ffn.2.weight") || ends_with(name, "wan_action_o.weight") ||
      ends_with(name, "wan_und_o.weight"))
    std /= std::sqrt(2.0 * double(c.video.num_layers));
  return with_std(std);
}

}  // namespace

std::vector<std::string> motus_synth_presets() { return {"tiny", "small", "full"}; }

ModelConfig motus_preset_config(const std::string& preset) {
  ModelConfig c;
  c.family = "motus";
  auto video = [&](int64_t heads, int64_t head_dim, int64_t ffn, int64_t layers, int64_t text_dim, int64_t freq_dim, int64_t in_dim) {
    c.video.num_heads = heads, c.video.head_dim = head_dim, c.video.hidden_dim = heads * head_dim, c.video.ffn_dim = ffn;
    c.video.num_layers = layers, c.video.text_dim = text_dim, c.video.freq_dim = freq_dim, c.video.eps = 1e-6;
    c.video.in_dim = c.video.out_dim = in_dim;
    c.action.num_heads = heads, c.action.head_dim = head_dim, c.action.num_layers = c.und.num_layers = layers;
  };
  auto expert = [&](int64_t action, int64_t action_ffn, int64_t horizon, int64_t registers, int64_t und, int64_t und_ffn, int64_t vlm) {
    c.action.hidden_dim = action, c.action.ffn_dim = action_ffn, c.action.horizon = horizon, c.action.num_registers = registers;
    c.und.hidden_dim = und, c.und.ffn_dim = und_ffn, c.und.vlm_input_dim = vlm;
  };
  if (preset == "tiny") {
    video(2, 16, 64, 2, 24, 16, 8);
    expert(24, 48, 8, 2, 16, 40, 20);
    c.text_len = 8, c.vlm_max_len = 6, c.latent_h = 4, c.latent_w = 6;
  } else if (preset == "small") {
    video(4, 32, 256, 4, 64, 64, 16);
    expert(64, 128, 16, 4, 48, 96, 64);
    c.text_len = 32, c.vlm_max_len = 24, c.latent_h = 8, c.latent_w = 10;
  } else if (preset == "full") {
    // Upstream's RoboTwin model (../shared/specs/motus.md section 1): Wan2.2-TI2V-5B, the 1024-wide action expert,
    // the 512-wide und expert, 384 x 320 frames.
    video(24, 128, 14336, 30, 4096, 256, 48);
    expert(1024, 4096, 16, 4, 512, 2048, 2048);
    c.text_len = 512, c.vlm_max_len = 256, c.latent_h = 24, c.latent_w = 20;
  } else {
    fail("unknown motus preset '", preset, "' (expected tiny, small or full)");
  }
  c.action.freq_dim = 256;  // upstream's ActionExpert hard-codes it
  c.action.eps = 1e-6, c.und.eps = 1e-5;
  c.action.action_dim = 14, c.proprio_dim = 14;  // RoboTwin's bimanual layout
  c.und.vlm_projector_type = "mlp3x_silu";
  c.num_video_frames = 8;
  c.shift = 1.0;
  for (int k = 1; k <= 10; ++k) c.budgets.push_back(k);
  c.has_interval = c.has_scheduler = false;
  return c;
}

void synthesize_motus_export(const fs::path& dir, const SynthOptions& o, const std::function<void(const std::string&)>& progress) {
  if (o.task != "robotwin") fail("--task: motus's presets have RoboTwin's layout only, got '", o.task, "'");
  if (o.lora_rank != -1) fail("--lora-rank: a motus export has no adapter yet (issue 22)");
  const ModelConfig c = motus_preset_config(o.preset);
  const ModelGraphs graphs = build_motus(c);
  std::vector<synth::Spec> specs;
  std::set<std::string> seen;
  for (const Graph* g : {&graphs.prologue, &graphs.step})
    for (ValueId id : g->weights()) {
      const Value& v = g->value(id);
      if (!seen.insert(v.name).second) continue;
      synth::Spec spec{v.name, v.name, v.shape, init_for(v.name, v.shape, c), {}};
      if (ends_with(v.name, "input_encoder.pos_embedding")) spec.values = sincos_table(v.shape[1], v.shape[2]);
      specs.push_back(std::move(spec));
    }
  fs::create_directories(dir);
  auto say = [&](const std::string& line) { if (progress) progress(line); };
  json j = json::parse(config_to_json(c));
  j["synth"] = {{"preset", o.preset}, {"task", o.task}, {"seed", o.seed}};
  write_file_atomically(dir / "config.json", j.dump(2) + "\n");
  say(cat("config.json: motus preset ", o.preset, " (seed ", o.seed, "; a teacher: no adapter, no scheduler)"));
  synth::write_base_weights(dir, specs, o.dtype, o.seed, o.shards, progress);
  // min/max over one range per joint, for the state and the actions alike: center m in [-1, 1), half-range h in
  // [1, 2), min = m - h, max = m + h.
  const size_t P = size_t(c.proprio_dim);
  const std::vector<double> m = synth::random_vector(o.seed, "stats.center", P, 0.0, 1.0);
  const std::vector<double> h = synth::random_vector(o.seed, "stats.half_range", P, 1.5, 0.5);
  std::vector<double> lo(P), hi(P);
  for (size_t i = 0; i < P; ++i) lo[i] = m[i] - h[i], hi[i] = m[i] + h[i];
  write_file_atomically(dir / "stats.json", json{{"normalization", "min_max"}, {"min", lo}, {"max", hi}}.dump(2) + "\n");
  say("stats.json: min_max, one range per joint for state and action");
}

}  // namespace wam
