// The `.wamb` bundle: one file that is valid safetensors (any safetensors reader lists it). Its tensors are
// the GEMM weights packed in the layout the kernels read (F32 or BF16), first, each on a 64-byte boundary of the
// file; then the other weights as F32 and the graphs' constants (deduplicated). Its `__metadata__` holds
//   wam.format          "anystep-wam-bundle"
//   wam.format_version  "1"
//   wam.manifest        JSON: family, config, stats, gemm dtype, budgets, intervals, the compiled graphs
//                       (the instruction's, if any, the image encoder's, if any, prologue, one step structure with a constant index per interval, the scheduler
//                       unless the model has none, and
//                       with --keep-lora the teacher's prologue and step),
//                       the weight index (packed or plain, shape) and the compiler's report
//   wam.manifest_fnv1a  a checksum of the manifest text, so a modified manifest is detected at load
// Loading maps the file read-only, checks the format version and the checksum, rebuilds every graph through
// the IR's shape rules and checks every tensor reference against the file.
#pragma once

#include <filesystem>
#include <functional>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "graph/ir.h"
#include "graph/model_config.h"
#include "graph/pipeline.h"
#include "importer/export.h"
#include "importer/safetensors.h"

namespace wam {

// 2: the instruction's graph split out of the prologue (bundles of version 1 are refused: convert again).
constexpr int kBundleFormatVersion = 2;

struct ConvertOptions {
  DType dtype = DType::F32;   // of the packed GEMM weights
  std::vector<int> budgets;   // empty: the export's
  bool keep_lora = false;
  bool force = false;         // overwrite an existing output
  // The Wan2.2 VAE checkpoint (importer/wan_vae.h) whose encoder the bundle gains, for camera images as input;
  // empty: none (the bundle takes obs_latent only).
  std::filesystem::path vae;
};

// Imports EXPORT_DIR, compiles it and writes the bundle to `out` atomically (a temporary file beside it,
// renamed at the end). Refuses to overwrite an existing file unless `force`. `progress` gets a line per stage.
nlohmann::json convert_export(const std::filesystem::path& export_dir, const std::filesystem::path& out,
                              const ConvertOptions& options, const std::function<void(const std::string&)>& progress = {});

class Bundle {
 public:
  static Bundle open(const std::filesystem::path& path);

  const std::filesystem::path& path() const { return path_; }
  const ModelConfig& config() const { return config_; }
  const NormStats& stats() const { return stats_; }
  DType gemm_dtype() const { return gemm_dtype_; }
  // The instruction's graph (graph/passes/instruction_split.h): no nodes if nothing depends on the
  // instruction alone. The prologue reads its outputs.
  bool has_instruction() const { return !instruction_->nodes().empty(); }
  const Graph& instruction() const { return *instruction_; }
  const Graph& prologue() const { return *prologue_; }
  // The camera canvas's encoder (graph/builders/wan_vae.h: `pixels` in, the prologue's `obs_latent` out), in
  // bundles converted with --vae; no nodes otherwise.
  bool has_encoder() const { return !encoder_->nodes().empty(); }
  const Graph& encoder() const { return *encoder_; }
  bool has_scheduler() const { return config_.has_scheduler; }
  const Graph& scheduler() const { return *scheduler_; }  // empty (no nodes) without a scheduler
  const std::vector<Interval>& intervals() const { return intervals_; }
  const Graph& step(size_t interval) const { return steps_.at(interval); }
  // The teacher (bundles converted with --keep-lora): its prologue, and its step with t and r inputs.
  bool has_teacher() const { return teacher_step_ != nullptr; }
  const Graph& teacher_prologue() const { return *teacher_prologue_; }
  const Graph& teacher_step() const { return *teacher_step_; }
  const TensorMap& plain_weights() const { return plain_; }    // F32, borrowed from the mapping
  const TensorMap& packed_weights() const { return packed_; }  // packed GEMM weights, borrowed
  // Packed weights not at a 64-byte address: those of bundles written before their alignment (still read
  // and correct, but their GEMMs are slower: `wam convert` again).
  size_t misaligned_packed_weights() const;
  const nlohmann::json& manifest() const { return manifest_; }
  uint64_t file_size() const { return file_->file_size(); }
  void prefault() const { file_->prefault(); }  // see SafetensorsFile::prefault
  void lock() const { file_->lock(); }          // see SafetensorsFile::lock

 private:
  std::filesystem::path path_;
  std::shared_ptr<SafetensorsFile> file_;
  nlohmann::json manifest_;
  ModelConfig config_;
  NormStats stats_;
  DType gemm_dtype_ = DType::F32;
  std::unique_ptr<Graph> instruction_, encoder_, prologue_, scheduler_, teacher_prologue_, teacher_step_;
  std::vector<Interval> intervals_;
  std::vector<Graph> steps_;
  TensorMap plain_, packed_;
};

}  // namespace wam
