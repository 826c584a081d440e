// `wam synth`: writes a complete, deterministic export with the real names and file formats
// (docs/export-format.md) for a preset of the fastwam or the motus family. Weights come from a counter-based generator
// keyed by (seed, tensor name), so every tensor is reproducible on any machine and independent of file order.
// Initialization keeps activations of order 1 through all layers (docs/synth.md).
#pragma once

#include <filesystem>
#include <functional>
#include <string>
#include <vector>

#include "base/dtype.h"
#include "graph/model_config.h"

namespace wam {

struct SynthOptions {
  std::string family = "fastwam";
  std::string preset = "tiny";    // tiny | small | base | full: widths and depths
  std::string task = "robotwin";  // robotwin | libero: the layout (A, P, latent size, stats, gate arms); docs/synth.md
  uint64_t seed = 0;
  int64_t lora_rank = -1;       // -1: the preset's default (128 for base and full)
  DType dtype = DType::F32;     // of the base and adapter weights: F32 or BF16
  int shards = 1;               // > 1 writes an HF sharded checkpoint with model.safetensors.index.json
  // The base model alone, as the released FastWAM checkpoints: no adapter/, no scheduler.safetensors, no
  // interval, scheduler or thresholds section. Its base weights are the student's, byte for byte.
  bool teacher_only = false;
};

std::vector<std::string> synth_presets();
std::vector<std::string> synth_tasks();  // robotwin (the default), libero
// The preset in a task's layout: robotwin 14-D actions and state at the preset's latent size; libero 7-D
// actions, 8-D state and a 14 x 28 latent (98 video tokens). Throws for an unknown preset or task.
ModelConfig preset_config(const std::string& preset, const std::string& task = "robotwin");
// The task's camera canvas (observation.canvas) for a latent of latent_h x latent_w, the canvas being 16 times
// that in pixels. At the release's latents it is upstream's deployment canvas (RoboTwin 24 x 20: head 256 x 320
// over two 128 x 160 wrists, stretched; LIBERO 14 x 28: agentview and wrist, 224 x 224 each, rotated 180
// degrees and cover-cropped); at RoboTwin's smaller preset latents the same arrangement, the head taking
// 2/3 of the height rounded to 16 pixels (docs/synth.md).
CanvasConfig task_canvas(const std::string& task, int64_t latent_h, int64_t latent_w);
// The gate's arms in a task's action layout: robotwin_gate_arms(), or libero's one arm [[0..5]] (gripper 6).
std::vector<std::vector<int>> task_gate_arms(const std::string& task);
// The adapted projections: adapter_config.json's target_modules, a PEFT regex over module paths.
std::string synth_lora_targets();

// Writes the export into `dir`, which must not exist or be empty. `progress` receives one line per step.
void synthesize_export(const std::filesystem::path& dir, const SynthOptions& options,
                       const std::function<void(const std::string&)>& progress = {});

// The motus family (importer/motus_synth.cpp; docs/synth.md): presets tiny, small and full (upstream's real
// sizes), in RoboTwin's layout; a motus export is a teacher (no adapter, no scheduler) so far.
std::vector<std::string> motus_synth_presets();
ModelConfig motus_preset_config(const std::string& preset);
// synthesize_export's motus branch, once the common options are checked.
void synthesize_motus_export(const std::filesystem::path& dir, const SynthOptions& options,
                             const std::function<void(const std::string&)>& progress);

}  // namespace wam
