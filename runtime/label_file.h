// Label files (docs/labels.md): what `wam label` writes and `wam label merge` joins, one safetensors file of
// N rows, in this order:
//   features.<group> F32 [N, dim]  the scheduler's input features, one tensor per group (fastwam_feature_groups)
//   kappa_dir, kappa_rel F32 [N, M] the teacher's risk statistics per modality
//   benefit F32 [N, B, M]           S_{K,m} for each of the config's B budgets
//   noise F32 [N, H, A]             each sample's x_1 (given in its file, or generated from the seed and its name)
//   sample_id I64 [N]               the sample's index in `samples` (ascending)
// and `__metadata__`: wam.format "anystep-wam-labels", wam.format_version "1", `model` (its identity: kind,
// file name, bytes, sha256), `config` (its config.json as the engine reads it), `labels` (reference steps,
// solver, epsilon, seed, budgets, modalities, feature groups, chunk), `samples` (the data set: a JSON array of
// its file names) and, in a shard of n > 1, `shard` "i/n". A run's shards split the samples into n contiguous
// ranges; merging all n gives the file of the unsharded run, byte for byte.
// A run in progress keeps one record file per finished sample in `<LABELS>.partial/`, so that a run started
// again with the same arguments skips them (resume).
#pragma once

#include <cstdint>
#include <filesystem>
#include <string>
#include <utility>
#include <vector>

#include "base/tensor.h"
#include "graph/model_config.h"
#include "runtime/call_io.h"
#include "runtime/labels.h"

namespace wam {

constexpr const char* kLabelFormat = "anystep-wam-labels";
constexpr int kLabelFormatVersion = 1;

// The whole labelling run a label file (or a shard of one) belongs to. Shards of one run have equal runs.
struct LabelRun {
  std::string model;   // JSON object: the model's identity (model_identity)
  std::string config;  // the model's config.json (config_to_json)
  int reference_steps = 0;
  double epsilon = 0;
  uint64_t seed = 0;   // of the noise of samples that have none
  std::vector<int> budgets;
  std::vector<std::string> modalities;
  std::vector<std::pair<std::string, int64_t>> groups;  // feature groups and their widths
  int64_t horizon = 0, action_dim = 0;
  std::vector<std::string> samples;  // the data set's file names, sorted; sample_id indexes them
  bool operator==(const LabelRun&) const = default;
  std::string labels_json() const;   // the `labels` metadata
  std::string key() const;           // a digest of the whole run, carried by resume records
};

// The run for labelling `model` (at `model_path`) over `samples` with `options`.
LabelRun make_label_run(const std::filesystem::path& model_path, const ModelConfig& config, const Labeller& labeller,
                        const LabelOptions& options, uint64_t seed, std::vector<std::string> samples);

// The identity of a bundle file or an export directory: {"kind", "name", "bytes", "sha256"} (of the bundle's
// bytes; of an export's files, each by its path inside it).
std::string model_identity(const std::filesystem::path& model);

struct Shard {
  int index = 0, count = 1;
  bool operator==(const Shard&) const = default;
  std::string name() const;  // "i/n"
};
Shard parse_shard(const std::string& text);  // "i/n" with 0 <= i < n; errors name --shard
// Shard i of n holds the sample ids [floor(i S / n), floor((i + 1) S / n)).
std::pair<int64_t, int64_t> shard_range(const Shard& shard, int64_t samples);

// Rows of a label file: the tensors above, each held as [rows, ...] bytes.
struct LabelTable {
  LabelRun run;
  Shard shard;
  int64_t rows = 0;
  struct Column {
    std::string name;
    DType dtype;
    Shape row_shape;
    std::vector<std::byte> data;
  };
  std::vector<Column> columns;  // in file order

  std::vector<int64_t> sample_ids() const;
  const Column& column(const std::string& name) const;  // throws naming it
};

LabelTable empty_label_table(const LabelRun& run, const Shard& shard);
void append_label_row(LabelTable& table, int64_t sample_id, const SampleLabels& labels, const Tensor& noise);

// Writes atomically; refuses an existing `path` unless `force`.
void write_label_file(const std::filesystem::path& path, const LabelTable& table, bool force);
// Reads and checks a label file: format and version, metadata, every tensor's dtype and shape, sample ids
// ascending, in the data set and in the shard's range. Errors name the file and the field or tensor.
LabelTable read_label_file(const std::filesystem::path& path);
// Joins the n shards of one run (in any order) into the unsharded run's table: every shard exactly once, all
// of the same run. Errors name the file that does not fit.
LabelTable merge_label_files(const std::vector<std::filesystem::path>& shards);

// The samples of a data directory: its `*.safetensors` files (not its subdirectories), sorted by name.
std::vector<std::string> list_label_samples(const std::filesystem::path& dir);
// One sample's inputs from its file: a `wam run` input or output file (outputs are passed over). text,
// state and obs_latent must be there; noise, if absent, is generated from (seed, the file's name).
CallInputs read_label_sample(const ModelConfig& config, const std::filesystem::path& file, uint64_t seed);

// Resume records: `<output>.partial/<sample id, 9 digits>.safetensors`, one finished sample each (a one-row
// table), carrying the run's key.
std::filesystem::path label_partial_dir(const std::filesystem::path& output);
void write_label_record(const std::filesystem::path& dir, const LabelTable& one_row);
// The records in `dir` (none if it does not exist) as one table in id order. A record of another run or
// outside the shard's range is an error naming it.
LabelTable read_label_records(const std::filesystem::path& dir, const LabelRun& run, const Shard& shard);

}  // namespace wam
