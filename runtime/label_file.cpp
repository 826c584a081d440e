#include "runtime/label_file.h"

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <nlohmann/json.hpp>
#include <set>

#include "base/error.h"
#include "base/random.h"
#include "importer/config.h"
#include "importer/safetensors.h"
#include "runtime/sha256.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using json = nlohmann::ordered_json;

constexpr const char* kRecordFormat = "anystep-wam-label-record";

std::string hex64(uint64_t v) {
  static const char* digits = "0123456789abcdef";
  std::string out(16, '0');
  for (int i = 15; i >= 0; --i, v >>= 4) out[size_t(i)] = digits[v & 15];
  return out;
}

// The columns of a run's files, in file order, empty.
std::vector<LabelTable::Column> label_columns(const LabelRun& run) {
  const int64_t m = int64_t(run.modalities.size()), b = int64_t(run.budgets.size());
  std::vector<LabelTable::Column> columns;
  for (const auto& [group, dim] : run.groups) columns.push_back({"features." + group, DType::F32, {dim}, {}});
  columns.push_back({"kappa_dir", DType::F32, {m}, {}});
  columns.push_back({"kappa_rel", DType::F32, {m}, {}});
  columns.push_back({"benefit", DType::F32, {b, m}, {}});
  columns.push_back({"noise", DType::F32, {run.horizon, run.action_dim}, {}});
  columns.push_back({"sample_id", DType::I64, {}, {}});
  return columns;
}

std::string label_record_name(int64_t id) {
  char name[40];
  std::snprintf(name, sizeof name, "%09lld.safetensors", static_cast<long long>(id));
  return name;
}

template <class T>
void append(LabelTable::Column& c, const T* values, size_t count) {
  const auto* bytes = reinterpret_cast<const std::byte*>(values);
  c.data.insert(c.data.end(), bytes, bytes + count * sizeof(T));
}

LabelTable::Column& column_of(LabelTable& t, const std::string& name) {
  for (LabelTable::Column& c : t.columns)
    if (c.name == name) return c;
  fail("label table: no column '", name, "'");
}

std::vector<std::pair<std::string, Tensor>> table_tensors(const LabelTable& t) {
  std::vector<std::pair<std::string, Tensor>> out;
  for (const LabelTable::Column& c : t.columns) {
    Shape shape = {t.rows};
    shape.insert(shape.end(), c.row_shape.begin(), c.row_shape.end());
    Tensor tensor = Tensor::zeros(c.dtype, shape);
    if (!c.data.empty()) std::memcpy(tensor.mutable_data(), c.data.data(), c.data.size());
    out.emplace_back(c.name, tensor);
  }
  return out;
}

// The columns of `file` into `table` (its run set, no rows yet): exactly the run's tensors, each [rows, ...].
void read_columns(const SafetensorsFile& file, LabelTable& table) {
  const std::string where = file.path().string();
  if (!file.contains("sample_id")) fail(where, ": no tensor 'sample_id'");
  const SafetensorsEntry& ids = file.entry("sample_id");
  if (ids.shape.size() != 1) fail(where, ": sample_id: expected shape [N], got ", shape_str(ids.shape));
  table.rows = ids.shape[0];
  std::set<std::string> expected;
  for (LabelTable::Column& c : table.columns) {
    expected.insert(c.name);
    if (!file.contains(c.name)) fail(where, ": no tensor '", c.name, "' (a label file has ", table.columns.size(), " tensors; docs/labels.md)");
    const SafetensorsEntry& e = file.entry(c.name);
    Shape shape = {table.rows};
    shape.insert(shape.end(), c.row_shape.begin(), c.row_shape.end());
    if (e.dtype != c.dtype) fail(where, ": ", c.name, ": expected dtype ", dtype_name(c.dtype), ", got ", dtype_name(e.dtype));
    if (e.shape != shape) fail(where, ": ", c.name, ": expected shape ", shape_str(shape), " (this run's), got ", shape_str(e.shape));
    const Tensor t = file.tensor(c.name);
    const auto* bytes = static_cast<const std::byte*>(t.data());
    c.data.assign(bytes, bytes + t.nbytes());
  }
  for (const SafetensorsEntry& e : file.entries())
    if (!expected.count(e.name)) fail(where, ": tensor '", e.name, "' is not one a label file holds");
  const std::vector<int64_t> id = table.sample_ids();
  for (size_t i = 0; i < id.size(); ++i) {
    if (id[i] < 0 || id[i] >= int64_t(table.run.samples.size()))
      fail(where, ": sample_id[", i, "] = ", id[i], " is not a sample of the data set (", table.run.samples.size(), " samples)");
    if (i > 0 && id[i] <= id[i - 1]) fail(where, ": sample_id[", i, "] = ", id[i], " does not ascend (after ", id[i - 1], ")");
  }
  for (const LabelTable::Column& c : table.columns)
    if (c.dtype == DType::F32) {
      const float* v = reinterpret_cast<const float*>(c.data.data());
      for (size_t i = 0; i < c.data.size() / sizeof(float); ++i)
        if (!std::isfinite(v[i])) fail(where, ": ", c.name, ": element ", i, " is not finite");
    }
}

const std::string& meta(const SafetensorsFile& file, const std::string& key) {
  auto it = file.metadata().find(key);
  if (it == file.metadata().end()) fail(file.path().string(), ": __metadata__ has no '", key, "' (not a label file? docs/labels.md)");
  return it->second;
}

json parse_json(const SafetensorsFile& file, const std::string& key) {
  try {
    return json::parse(meta(file, key));
  } catch (const json::exception& e) {
    fail(file.path().string(), ": __metadata__ ", key, ": not JSON (", e.what(), ")");
  }
}

// The run a label file's metadata describes.
LabelRun read_run(const SafetensorsFile& file) {
  const std::string where = file.path().string();
  if (meta(file, "wam.format") != kLabelFormat)
    fail(where, ": __metadata__ wam.format is \"", meta(file, "wam.format"), "\", not \"", kLabelFormat, "\"");
  if (meta(file, "wam.format_version") != std::to_string(kLabelFormatVersion))
    fail(where, ": label format version ", meta(file, "wam.format_version"), "; this wam reads version ", kLabelFormatVersion);
  LabelRun run;
  run.model = meta(file, "model");
  run.config = meta(file, "config");
  with_context(where + ": __metadata__ config", [&] { parse_config(run.config); });
  try {
    const json labels = parse_json(file, "labels");
    run.reference_steps = labels.at("reference_steps").get<int>();
    run.epsilon = labels.at("epsilon").get<double>();
    run.seed = labels.at("seed").get<uint64_t>();
    run.budgets = labels.at("budgets").get<std::vector<int>>();
    run.modalities = labels.at("modalities").get<std::vector<std::string>>();
    for (const json& g : labels.at("feature_groups")) run.groups.emplace_back(g.at(0).get<std::string>(), g.at(1).get<int64_t>());
    run.horizon = labels.at("chunk").at(0).get<int64_t>();
    run.action_dim = labels.at("chunk").at(1).get<int64_t>();
    run.samples = parse_json(file, "samples").get<std::vector<std::string>>();
    if (!json::parse(run.model).at("sha256").is_string()) fail(where, ": __metadata__ model: its sha256 is not a string");
  } catch (const json::exception& e) {
    fail(where, ": __metadata__: a field of labels, samples or model is missing or of the wrong type (", e.what(), ")");
  }
  if (run.labels_json() != meta(file, "labels")) fail(where, ": __metadata__ labels: not as wam label writes it");
  return run;
}

// Why two runs differ, for the errors of merge.
std::string run_difference(const LabelRun& a, const LabelRun& b) {
  if (a.model != b.model) return cat("another model (", b.model, " vs ", a.model, ")");
  if (a.config != b.config) return "another config.json";
  if (a.samples != b.samples) return cat("another data set (", b.samples.size(), " vs ", a.samples.size(), " samples, or other names)");
  return cat("other options (", b.labels_json(), " vs ", a.labels_json(), ")");
}

}  // namespace

std::string LabelRun::labels_json() const {
  json groups_json = json::array();
  for (const auto& [group, dim] : groups) groups_json.push_back({group, dim});
  const json j = {{"reference_steps", reference_steps}, {"solver", "euler on the model's schedule"}, {"epsilon", epsilon},
                  {"seed", seed}, {"budgets", budgets}, {"modalities", modalities}, {"feature_groups", groups_json},
                  {"chunk", {horizon, action_dim}}};
  return j.dump();
}

std::string LabelRun::key() const {
  std::string all = model + "\n" + config + "\n" + labels_json() + "\n";
  for (const std::string& s : samples) all += s + "\n";
  return hex64(fnv1a(all));
}

LabelRun make_label_run(const fs::path& model_path, const ModelConfig& config, const Labeller& labeller, const LabelOptions& options,
                        uint64_t seed, std::vector<std::string> samples) {
  LabelRun run;
  run.model = model_identity(model_path);
  run.config = config_to_json(config);
  run.reference_steps = options.reference_steps;
  run.epsilon = options.epsilon;
  run.seed = seed;
  run.budgets = config.budgets;
  run.modalities = labeller.modalities();
  run.groups = labeller.feature_groups();
  run.horizon = config.action.horizon;
  run.action_dim = config.action.action_dim;
  run.samples = std::move(samples);
  return run;
}

std::string model_identity(const fs::path& model) {
  json id;
  if (fs::is_regular_file(model)) {
    id = {{"kind", "bundle"}, {"name", model.filename().string()}, {"bytes", fs::file_size(model)}, {"sha256", sha256_file_hex(model)}};
  } else if (fs::is_directory(model)) {
    // Every file of the export, by its path inside it, in name order.
    std::vector<std::string> files;
    for (const auto& e : fs::recursive_directory_iterator(model))
      if (e.is_regular_file()) files.push_back(fs::relative(e.path(), model).generic_string());
    std::sort(files.begin(), files.end());
    std::string listing;
    uint64_t bytes = 0;
    for (const std::string& f : files) {
      listing += f + " " + sha256_file_hex(model / f) + "\n";
      bytes += fs::file_size(model / f);
    }
    id = {{"kind", "export"}, {"name", model.filename().string()}, {"bytes", bytes}, {"sha256", sha256_hex(listing)}};
  } else {
    fail(model.string(), ": no such bundle or export directory");
  }
  return id.dump();
}

std::string Shard::name() const { return cat(index, "/", count); }

Shard parse_shard(const std::string& text) {
  const size_t slash = text.find('/');
  Shard s;
  auto number = [&](std::string_view part, int& out) {
    auto [end, ec] = std::from_chars(part.data(), part.data() + part.size(), out);
    return ec == std::errc() && end == part.data() + part.size() && !part.empty();
  };
  const std::string_view all(text);
  if (slash == std::string::npos || !number(all.substr(0, slash), s.index) || !number(all.substr(slash + 1), s.count) || s.count < 1 ||
      s.index < 0 || s.index >= s.count)
    fail("--shard: expected i/n with 0 <= i < n (e.g. 0/4), got '", text, "'");
  return s;
}

std::pair<int64_t, int64_t> shard_range(const Shard& shard, int64_t samples) {
  return {int64_t(shard.index) * samples / shard.count, int64_t(shard.index + 1) * samples / shard.count};
}

std::vector<int64_t> LabelTable::sample_ids() const {
  const Column& c = column("sample_id");
  std::vector<int64_t> out(static_cast<size_t>(rows));
  if (rows) std::memcpy(out.data(), c.data.data(), c.data.size());
  return out;
}

const LabelTable::Column& LabelTable::column(const std::string& name) const {
  for (const Column& c : columns)
    if (c.name == name) return c;
  fail("label table: no column '", name, "'");
}

LabelTable empty_label_table(const LabelRun& run, const Shard& shard) {
  LabelTable t;
  t.run = run;
  t.shard = shard;
  t.columns = label_columns(run);
  return t;
}

void append_label_row(LabelTable& t, int64_t sample_id, const SampleLabels& labels, const Tensor& noise) {
  const size_t m = t.run.modalities.size();
  if (labels.features.size() != t.run.groups.size() || labels.kappa_dir.size() != m || labels.kappa_rel.size() != m ||
      labels.benefit.size() != t.run.budgets.size() * m || noise.numel() != t.run.horizon * t.run.action_dim)
    fail("label table: a sample's labels do not have the run's sizes");
  for (size_t g = 0; g < t.run.groups.size(); ++g) {
    if (int64_t(labels.features[g].size()) != t.run.groups[g].second) fail("label table: feature ", t.run.groups[g].first, " has the wrong width");
    append(column_of(t, "features." + t.run.groups[g].first), labels.features[g].data(), labels.features[g].size());
  }
  auto floats = [](const std::vector<double>& v) { return std::vector<float>(v.begin(), v.end()); };
  const std::vector<float> dir = floats(labels.kappa_dir), rel = floats(labels.kappa_rel), benefit = floats(labels.benefit);
  append(column_of(t, "kappa_dir"), dir.data(), dir.size());
  append(column_of(t, "kappa_rel"), rel.data(), rel.size());
  append(column_of(t, "benefit"), benefit.data(), benefit.size());
  const std::vector<float> x1 = noise.to_f32();
  append(column_of(t, "noise"), x1.data(), x1.size());
  append(column_of(t, "sample_id"), &sample_id, 1);
  ++t.rows;
}

void write_label_file(const fs::path& path, const LabelTable& t, bool force) {
  if (fs::is_directory(path)) fail(path.string(), ": is a directory");
  if (fs::exists(path) && !force) fail(path.string(), ": exists; refusing to overwrite it (use --force)");
  std::map<std::string, std::string> metadata = {{"wam.format", kLabelFormat},
                                                 {"wam.format_version", std::to_string(kLabelFormatVersion)},
                                                 {"model", t.run.model},
                                                 {"config", t.run.config},
                                                 {"labels", t.run.labels_json()},
                                                 {"samples", json(t.run.samples).dump()}};
  if (t.shard.count > 1) metadata["shard"] = t.shard.name();
  write_safetensors(path, table_tensors(t), metadata);
}

LabelTable read_label_file(const fs::path& path) {
  const SafetensorsFile file = SafetensorsFile::open(path);
  LabelTable t = empty_label_table(read_run(file), Shard{});
  if (auto it = file.metadata().find("shard"); it != file.metadata().end())
    t.shard = with_context(path.string() + ": __metadata__ shard", [&] { return parse_shard(it->second); });
  read_columns(file, t);
  const auto [begin, end] = shard_range(t.shard, int64_t(t.run.samples.size()));
  const std::vector<int64_t> ids = t.sample_ids();
  if (t.rows != end - begin || (t.rows > 0 && (ids.front() != begin || ids.back() != end - 1)))
    fail(path.string(), ": holds ", t.rows, " rows, not the ", end - begin, " samples [", begin, ", ", end, ") of ",
         t.shard.count > 1 ? "shard " + t.shard.name() : std::string("the data set"));
  return t;
}

LabelTable merge_label_files(const std::vector<fs::path>& paths) {
  if (paths.empty()) fail("label merge: no shard files given");
  std::vector<LabelTable> shards;
  for (const fs::path& p : paths) shards.push_back(read_label_file(p));
  const LabelTable& first = shards.front();
  std::vector<int> at(size_t(first.shard.count), -1);
  for (size_t i = 0; i < shards.size(); ++i) {
    const LabelTable& s = shards[i];
    if (!(s.run == first.run))
      fail(paths[i].string(), ": from another labelling run than ", paths[0].string(), ": ", run_difference(first.run, s.run));
    if (s.shard.count != first.shard.count)
      fail(paths[i].string(), ": shard ", s.shard.name(), ", but ", paths[0].string(), " is shard ", first.shard.name(), " (one run's shards share n)");
    int& slot = at[size_t(s.shard.index)];
    if (slot >= 0) fail(paths[i].string(), ": shard ", s.shard.name(), " again (also ", paths[size_t(slot)].string(), ")");
    slot = int(i);
  }
  for (size_t k = 0; k < at.size(); ++k)
    if (at[k] < 0) fail("label merge: shard ", k, "/", first.shard.count, " is missing (give all ", first.shard.count, " shards)");
  LabelTable merged = empty_label_table(first.run, Shard{});
  for (int i : at) {
    const LabelTable& s = shards[size_t(i)];
    for (size_t c = 0; c < merged.columns.size(); ++c)
      merged.columns[c].data.insert(merged.columns[c].data.end(), s.columns[c].data.begin(), s.columns[c].data.end());
    merged.rows += s.rows;
  }
  return merged;
}

std::vector<std::string> list_label_samples(const fs::path& dir) {
  if (!fs::exists(dir)) fail("--data ", dir.string(), ": no such directory");
  if (!fs::is_directory(dir)) fail("--data ", dir.string(), ": not a directory (a folder of wam run input files)");
  std::vector<std::string> names;
  for (const auto& e : fs::directory_iterator(dir))
    if (e.is_regular_file() && e.path().extension() == ".safetensors") names.push_back(e.path().filename().string());
  std::sort(names.begin(), names.end());
  if (names.empty()) fail("--data ", dir.string(), ": no .safetensors files (each sample is a wam run input or output file)");
  return names;
}

CallInputs read_label_sample(const ModelConfig& config, const fs::path& file, uint64_t seed) {
  const SafetensorsFile f = SafetensorsFile::open(file);
  TensorMap given;
  for (const SafetensorsEntry& e : f.entries())
    if (!is_run_output(e.name)) given[e.name] = f.tensor(e.name);
  for (const char* name : {"text", "state", "obs_latent"})
    if (!given.count(name))
      fail(file.string(), ": no tensor '", name, "' (a sample gives its observation: text, state and obs_latent; only noise and ",
           "text_mask may be left out)");
  return with_context(file.string(), [&] {
    TensorMap generated;
    CallInputs in = complete_inputs(config, given, stream_key(seed, "label.sample." + file.filename().string()), generated);
    std::vector<float> action(size_t(config.action.horizon * config.action.action_dim));
    Outputs out;
    out.action = action;
    check_call(config, input_views(in), out, RunOptions{});  // every value finite and in range
    return in;
  });
}

fs::path label_partial_dir(const fs::path& output) { return fs::path(output.string() + ".partial"); }

void write_label_record(const fs::path& dir, const LabelTable& one) {
  if (one.rows != 1) fail("label record: expected one row, got ", one.rows);
  const int64_t id = one.sample_ids().front();
  fs::create_directories(dir);
  write_safetensors(dir / label_record_name(id), table_tensors(one),
                    {{"wam.format", kRecordFormat}, {"run", one.run.key()}, {"sample", one.run.samples.at(size_t(id))}});
}

LabelTable read_label_records(const fs::path& dir, const LabelRun& run, const Shard& shard) {
  LabelTable table = empty_label_table(run, shard);
  if (!fs::is_directory(dir)) return table;
  const auto [begin, end] = shard_range(shard, int64_t(run.samples.size()));
  std::vector<fs::path> records;  // written atomically: a killed run leaves no partial record under this name
  for (const auto& e : fs::directory_iterator(dir))
    if (e.is_regular_file() && e.path().extension() == ".safetensors") records.push_back(e.path());
  std::sort(records.begin(), records.end());  // the names are zero-padded ids: id order
  const std::string key = run.key();
  for (const fs::path& p : records) {
    const SafetensorsFile file = SafetensorsFile::open(p);
    auto field = [&](const char* k) {
      auto it = file.metadata().find(k);
      return it == file.metadata().end() ? std::string() : it->second;
    };
    if (field("wam.format") != kRecordFormat || field("run") != key)
      fail(p.string(), ": a record of another labelling run (another model, data set or options); remove ", dir.string(), " to start over");
    LabelTable one = empty_label_table(run, shard);
    read_columns(file, one);
    if (one.rows != 1) fail(p.string(), ": expected one row, got ", one.rows);
    const int64_t id = one.sample_ids().front();
    if (field("sample") != run.samples[size_t(id)] || p.filename() != label_record_name(id))
      fail(p.string(), ": its sample (", field("sample"), ", id ", id, ") does not match its name");
    if (id < begin || id >= end)
      fail(p.string(), ": sample ", id, " is outside shard ", shard.name(), " ([", begin, ", ", end, "): a record of another shard; ",
           "give each shard its own -o");
    for (size_t c = 0; c < table.columns.size(); ++c)
      table.columns[c].data.insert(table.columns[c].data.end(), one.columns[c].data.begin(), one.columns[c].data.end());
    ++table.rows;
  }
  return table;
}

}  // namespace wam
