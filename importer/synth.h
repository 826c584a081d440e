// `wam synth`: writes a complete, deterministic export with the real names and file formats
// (docs/export-format.md) for a preset of the fastwam family. Weights come from a counter-based generator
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
  std::string preset = "tiny";  // tiny | small | base | full
  uint64_t seed = 0;
  int64_t lora_rank = -1;       // -1: the preset's default (128 for base and full)
  DType dtype = DType::F32;     // of the base and adapter weights: F32 or BF16
  int shards = 1;               // > 1 writes an HF sharded checkpoint with model.safetensors.index.json
};

std::vector<std::string> synth_presets();
ModelConfig preset_config(const std::string& preset);  // throws for an unknown preset
// The adapted projections: adapter_config.json's target_modules, a PEFT regex over module paths.
std::string synth_lora_targets();

// Writes the export into `dir`, which must not exist or be empty. `progress` receives one line per step.
void synthesize_export(const std::filesystem::path& dir, const SynthOptions& options,
                       const std::function<void(const std::string&)>& progress = {});

}  // namespace wam
