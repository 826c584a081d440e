// An export directory (docs/export-format.md), imported and validated as a whole: config, base weights
// (single file or HF shards, FastWAM or diffusers names), LoRA adapter, scheduler and normalization stats.
// The adapter and the scheduler are optional: a teacher-only export (the released FastWAM checkpoints) has
// neither, and its config no interval, scheduler or thresholds section.
// Every tensor a graph needs must be present with exactly the right shape and every tensor in the files must
// be used; otherwise the import fails listing what is missing, misshapen or unused.
#pragma once

#include <filesystem>
#include <map>
#include <optional>
#include <string>
#include <vector>

#include "graph/builders/fastwam.h"
#include "graph/builders/motus.h"
#include "graph/model_config.h"
#include "importer/lora.h"
#include "importer/safetensors.h"

namespace wam {

// The frozen ECDFs and settings of the training-free gating baseline (stats.json's optional "gate" object;
// docs/export-format.md; runtime/gate.h computes the metrics). Each ECDF is F(x) = #{samples <= x} / n.
struct GateStats {
  std::vector<double> coordination;    // samples of C_raw, each in [0, 2]
  std::vector<double> visual;          // samples of V_raw, each in [0, 2]
  std::vector<double> combined;        // samples of S_CV, each in [0, 1]
  std::vector<std::vector<int>> arms;  // joint indices of each arm into the action's A columns
  int max_budget = 10;                 // K of N = min(K, floor(K u^gamma) + 1), in 1..64
  double gamma = 1.6965;               // > 0
  bool operator==(const GateStats&) const = default;
};

// The RoboTwin 14-D layout's arms (each arm: 6 joints then its gripper, which the gate leaves out).
std::vector<std::vector<int>> robotwin_gate_arms();

// Checks what the gate's formulas rely on; errors name the field path ("gate.arms[1][2]: ...").
void check_gate_stats(const GateStats& gate, int64_t action_dim);

// stats.json (docs/export-format.md). fastwam: z-score in the engine's form (mean, std); motus: none, or one
// min / max for state and action.
enum class Normalization { z_score, none, min_max };

struct NormStats {
  Normalization mode = Normalization::z_score;
  std::vector<double> state_mean, state_std, action_mean, action_std;  // z_score
  std::vector<double> min, max;                                        // min_max: [proprio_dim] each
  std::optional<GateStats> gate;  // absent in exports without a "gate" section: the gate policy cannot run
  bool has_gate() const { return gate.has_value(); }
};

// Tensors of the weight files that the model does not use, recognised by the family's name map and left out:
// reported (wam inspect), never silently dropped. Motus: its modules' repeated handles on the experts, its VLM.
struct IgnoredTensors {
  std::string rule;
  int64_t tensors = 0, elements = 0;
  std::string example;  // the first such name
};

struct Export {
  std::filesystem::path dir;
  ModelConfig config;
  NormStats stats;
  Adapter adapter;            // empty without an adapter/ directory
  LoraMap lora;               // what the graph builder needs to place the side paths
  int64_t lora_expected = 0;  // base projections adapter_config's target_modules selects (all must be adapted)
  TensorMap weights;          // every weight of the denoiser graphs, by canonical / engine name (borrowed views)
  TensorMap scheduler_weights;  // empty for a model without a scheduler
  std::vector<std::filesystem::path> weight_files;  // base files, for reporting
  std::string weight_naming;  // "fastwam", or "diffusers" if any name needed mapping; "motus"
  std::vector<IgnoredTensors> ignored;  // by rule, in the order the rules first matched

  // The denoiser's and the scheduler's weights in one map (their names never collide: checked at load).
  TensorMap all_weights() const;

  // Graphs: the student (adapters + interval branch, where the export has them) and the teacher (neither).
  // For a teacher-only export the two are the same model.
  ModelGraphs student_graphs() const;
  ModelGraphs teacher_graphs() const;
};

Export load_export(const std::filesystem::path& dir);

NormStats parse_stats(const std::string& json_text, const std::string& label, int64_t state_dim, int64_t action_dim);
// motus's stats.json: {"normalization": "none"} or {"normalization": "min_max", "min": [P], "max": [P]}, one
// min / max for state and action (so P = action_dim), max > min for every entry.
NormStats parse_motus_stats(const std::string& json_text, const std::string& label, int64_t state_dim, int64_t action_dim);

// Compares what a set of graphs needs with what files provide. Throws one error listing (up to 20 of each)
// the missing, misshapen and unused tensors, with the file each one came from.
struct ProvidedTensor {
  Shape shape;
  std::string file;
};
void check_tensor_set(const std::map<std::string, Shape>& required, const std::map<std::string, ProvidedTensor>& provided,
                      const std::string& what);

}  // namespace wam
