// LoRA adapters: reads an export's adapter/ directory in any of the four namings trained checkpoints come in,
// and resolves every key to a base projection of the model. Scale s = alpha / r (alpha / sqrt(r) with rsLoRA).
//
//   PEFT        base_model.model.<P>.lora_A.weight [r, in], .lora_B.weight [out, r] (.lora_B.bias [out])
//   diffusers   transformer.<P in diffusers naming>.lora_A.weight / .lora_B.weight
//   ComfyUI     diffusion_model.<P>.lora_down.weight / .lora_up.weight, optional .alpha (scalar), .diff_b [out]
//   kohya       lora_unet_<P with '.' -> '_'>.lora_down.weight / .lora_up.weight, optional .alpha
//
// alpha: a per-module `.alpha` tensor wins; else adapter_config.json's `lora_alpha`; with neither, alpha = r.
// Whole-module tensors listed in `modules_to_save` (PEFT) are returned by canonical name
// (base_model.model.mixtures.action.interval_embedding.0.weight -> mixtures.action.interval_embedding.0.weight).
// Every key must resolve; an import fails listing the keys that match no base projection or saved module.
#pragma once

#include <filesystem>
#include <map>
#include <memory>
#include <regex>
#include <string>
#include <vector>

#include "base/tensor.h"

namespace wam {

struct LoraAdapter {
  std::string projection;  // canonical base projection path, e.g. "mixtures.action.blocks.0.self_attn.q"
  Tensor down;             // A [rank, in]
  Tensor up;               // B [out, rank]
  Tensor bias_delta;       // [out], or undefined
  double scale = 1.0;
  int64_t rank() const { return down.dim(0); }
};

struct AdapterConfig {
  std::string peft_type = "LORA";
  int64_t r = 0;
  double lora_alpha = 0;
  bool use_rslora = false;
  std::vector<std::string> target_modules;
  bool target_modules_is_regex = false;  // PEFT's single-string form: a regex matched against the whole path
  std::vector<std::string> modules_to_save;
  // That regex, compiled once by parse_adapter_config (null for a list or "all-linear"); shared by copies.
  std::shared_ptr<const std::regex> target_regex;
};

// PEFT's rule for whether `module_path` is adapted: a list entry equals the path or is a "."-suffix of it; a
// string is a regex that must match the whole path; "all-linear" matches every projection. Throws wam::Error
// for a regex config that parse_adapter_config did not make (its regex not compiled).
bool adapter_targets_module(const AdapterConfig& config, const std::string& module_path);

struct Adapter {
  AdapterConfig config;
  std::string naming;                        // "peft", "diffusers", "comfyui" or "kohya"
  std::vector<LoraAdapter> lora;             // sorted by projection
  std::map<std::string, Tensor> saved;       // modules_to_save tensors by canonical name
};

// What the adapter may refer to: base projections (canonical path -> weight shape [out, in]) and the tensors
// that modules_to_save may provide (canonical name -> shape).
struct AdapterTargets {
  std::map<std::string, Shape> projections;
  std::map<std::string, Shape> saved;
};

// Reads ADAPTER_DIR/adapter_config.json (optional for the ComfyUI and kohya namings) and
// ADAPTER_DIR/adapter_model.safetensors. `canonical` maps a module path in a foreign naming (diffusers) to
// the canonical one. Throws wam::Error naming the file and the keys.
Adapter read_adapter(const std::filesystem::path& adapter_dir, const AdapterTargets& targets,
                     std::string (*canonical)(const std::string&));

// Parses adapter_config.json text; errors name `label` and the field.
AdapterConfig parse_adapter_config(const std::string& json_text, const std::string& label);

}  // namespace wam
