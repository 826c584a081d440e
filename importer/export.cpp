#include "importer/export.h"

#include <algorithm>
#include <cmath>
#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>

#include "base/error.h"
#include "base/text_file.h"
#include "importer/strict_json.h"
#include "importer/config.h"
#include "importer/confined_path.h"
#include "importer/name_map.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;

void require_file(const fs::path& path, const char* what) {
  if (!fs::is_regular_file(path)) fail(path.string(), ": missing (", what, "; see docs/export-format.md)");
}

std::map<std::string, Shape> weights_of(std::initializer_list<const Graph*> graphs) {
  std::map<std::string, Shape> out;
  for (const Graph* g : graphs)
    for (ValueId id : g->weights()) out[g->value(id).name] = g->value(id).shape;
  return out;
}

void check_float(const Tensor& t, const std::string& name, const std::string& file) {
  if (t.dtype() != DType::F32 && t.dtype() != DType::BF16 && t.dtype() != DType::F16)
    fail(file, ": tensor '", name, "' has dtype ", dtype_name(t.dtype()), "; weights must be F32, BF16 or F16");
}

std::vector<double> number_array(const json& j, const std::string& field, size_t size, bool non_negative) {
  if (!j.is_array()) fail(field, ": expected an array of ", size, " numbers");
  if (j.size() != size) fail(field, ": expected ", size, " numbers, got ", j.size());
  std::vector<double> out;
  for (size_t i = 0; i < j.size(); ++i) {
    if (!j[i].is_number()) fail(field, "[", i, "]: expected a number, got ", j[i].dump());
    const double v = j[i].get<double>();
    if (!std::isfinite(v) || (non_negative && v < 0)) fail(field, "[", i, "]: expected a finite", non_negative ? " non-negative" : "", " number, got ", v);
    out.push_back(v);
  }
  return out;
}

// A frozen ECDF's samples: a non-empty array of numbers (their ranges: check_gate_stats).
std::vector<double> sample_array(const json& j, const std::string& field) {
  if (!j.is_array() || j.empty()) fail(field, ": expected a non-empty array of numbers");
  std::vector<double> out;
  for (size_t i = 0; i < j.size(); ++i) {
    if (!j[i].is_number()) fail(field, "[", i, "]: expected a number, got ", j[i].dump());
    out.push_back(j[i].get<double>());
  }
  return out;
}

// stats.json's optional "gate" object (docs/export-format.md): types here, ranges in check_gate_stats.
GateStats parse_gate(const json& g, int64_t action_dim) {
  if (!g.is_object()) fail("gate: expected an object {\"coordination\": [...], \"visual\": [...], \"combined\": [...], ...}");
  for (const auto& item : g.items())
    if (item.key() != "coordination" && item.key() != "visual" && item.key() != "combined" && item.key() != "arms" &&
        item.key() != "max_budget" && item.key() != "gamma")
      fail("gate.", item.key(), ": unknown field (expected coordination, visual, combined, arms, max_budget, gamma)");
  GateStats s;
  for (const char* key : {"coordination", "visual", "combined"})
    if (!g.contains(key)) fail("gate.", key, ": missing (the frozen ECDF samples)");
  s.coordination = sample_array(g["coordination"], "gate.coordination");
  s.visual = sample_array(g["visual"], "gate.visual");
  s.combined = sample_array(g["combined"], "gate.combined");
  if (g.contains("arms")) {
    const json& arms = g["arms"];
    if (!arms.is_array() || arms.empty()) fail("gate.arms: expected a non-empty array of arrays of joint indices");
    for (size_t a = 0; a < arms.size(); ++a) {
      if (!arms[a].is_array()) fail("gate.arms[", a, "]: expected an array of joint indices, got ", arms[a].dump());
      std::vector<int>& arm = s.arms.emplace_back();
      for (size_t k = 0; k < arms[a].size(); ++k) {
        const json& j = arms[a][k];
        if (!j.is_number_integer()) fail("gate.arms[", a, "][", k, "]: expected an integer joint index, got ", j.dump());
        const int64_t joint = j.get<int64_t>();
        if (joint < 0 || joint >= action_dim)
          fail("gate.arms[", a, "][", k, "]: joint ", joint, " is out of range for action_dim ", action_dim);
        arm.push_back(int(joint));
      }
    }
  } else if (action_dim == 14) {
    s.arms = robotwin_gate_arms();
  } else {
    fail("gate.arms: missing; it may be left out only for action_dim 14 (the RoboTwin arms [[0..5], [7..12]]), not ",
         action_dim);
  }
  if (g.contains("max_budget")) {
    const json& k = g["max_budget"];
    if (!k.is_number_integer() || k.get<int64_t>() < 1 || k.get<int64_t>() > 64)
      fail("gate.max_budget: expected an integer in 1..64, got ", k.dump());
    s.max_budget = k.get<int>();
  }
  if (g.contains("gamma")) {
    if (!g["gamma"].is_number()) fail("gate.gamma: expected a number, got ", g["gamma"].dump());
    s.gamma = g["gamma"].get<double>();
  }
  check_gate_stats(s, action_dim);
  return s;
}

// The adapter of an export (docs/export-format.md): its projections become side paths, its modules_to_save
// (the interval embedding) weights; every projection target_modules selects must carry an adapter.
void load_adapter(Export& ex, const fs::path& dir, const AdapterTargets& targets, std::map<std::string, ProvidedTensor>& provided) {
  ex.adapter = read_adapter(dir / "adapter", targets, &fastwam_canonical_name);
  const std::string adapter_file = (dir / "adapter" / "adapter_model.safetensors").string();
  for (const auto& [name, t] : ex.adapter.saved) {
    check_float(t, name, adapter_file);
    provided[name] = {t.shape(), adapter_file};
    ex.weights[name] = t;
  }
  // Every projection target_modules selects must carry an adapter: a file that lacks some is incomplete.
  std::vector<std::string> unadapted;
  for (const auto& target : targets.projections) {
    const std::string& projection = target.first;  // not a structured binding: clang 14 cannot capture one
    if (!adapter_targets_module(ex.adapter.config, projection)) continue;
    ++ex.lora_expected;
    const bool found = std::any_of(ex.adapter.lora.begin(), ex.adapter.lora.end(),
                                   [&](const LoraAdapter& a) { return a.projection == projection; });
    if (!found) unadapted.push_back(projection);
  }
  if (!unadapted.empty() && !ex.adapter.config.target_modules.empty()) {
    std::string list;
    for (size_t i = 0; i < unadapted.size() && i < 20; ++i) list += "\n    " + unadapted[i];
    if (unadapted.size() > 20) list += cat("\n    ... and ", unadapted.size() - 20, " more");
    fail(adapter_file, ": target_modules selects ", ex.lora_expected, " projections but ", unadapted.size(),
         " have no adapter:", list);
  }
  if (ex.adapter.config.target_modules.empty()) ex.lora_expected = static_cast<int64_t>(ex.adapter.lora.size());

  for (const LoraAdapter& a : ex.adapter.lora) {
    check_float(a.down, a.projection + " (lora down)", adapter_file);
    check_float(a.up, a.projection + " (lora up)", adapter_file);
    ex.lora[a.projection] = LoraSpec{a.rank(), a.scale, a.bias_delta.defined()};
    ex.weights[lora_down_name(a.projection)] = a.down;
    ex.weights[lora_up_name(a.projection)] = a.up;
    if (a.bias_delta.defined()) ex.weights[lora_bias_name(a.projection)] = a.bias_delta;
  }
}

}  // namespace

std::vector<std::vector<int>> robotwin_gate_arms() { return {{0, 1, 2, 3, 4, 5}, {7, 8, 9, 10, 11, 12}}; }

void check_gate_stats(const GateStats& gate, int64_t action_dim) {
  auto samples = [](const std::vector<double>& v, const char* field, double high) {
    if (v.empty()) fail(field, ": expected a non-empty array of numbers");
    for (size_t i = 0; i < v.size(); ++i)
      if (!std::isfinite(v[i]) || v[i] < 0 || v[i] > high)
        fail(field, "[", i, "]: expected a finite number in [0, ", high, "], got ", v[i]);
  };
  // C_raw <= 2 and V_raw <= 2 by construction (sums of differences of distributions; |D1 - D2| <= D1 + D2).
  samples(gate.coordination, "gate.coordination", 2.0);
  samples(gate.visual, "gate.visual", 2.0);
  samples(gate.combined, "gate.combined", 1.0);
  if (gate.arms.empty()) fail("gate.arms: expected a non-empty array of arrays of joint indices");
  for (size_t a = 0; a < gate.arms.size(); ++a) {
    const std::vector<int>& arm = gate.arms[a];
    if (arm.empty()) fail("gate.arms[", a, "]: expected at least one joint index");
    for (size_t k = 0; k < arm.size(); ++k) {
      if (arm[k] < 0 || arm[k] >= action_dim)
        fail("gate.arms[", a, "][", k, "]: joint ", arm[k], " is out of range for action_dim ", action_dim);
      for (size_t m = 0; m < k; ++m)
        if (arm[m] == arm[k]) fail("gate.arms[", a, "][", k, "]: joint ", arm[k], " is listed twice");
    }
  }
  if (gate.max_budget < 1 || gate.max_budget > 64) fail("gate.max_budget: expected an integer in 1..64, got ", gate.max_budget);
  if (!std::isfinite(gate.gamma) || gate.gamma <= 0) fail("gate.gamma: expected a finite positive number, got ", gate.gamma);
}

NormStats parse_stats(const std::string& text, const std::string& label, int64_t state_dim, int64_t action_dim) {
  json root;
  root = with_context(label, [&] { return parse_strict_json(text, "field"); });
  return with_context(label, [&] {
    NormStats s;
    auto group = [&](const char* key, int64_t size, std::vector<double>& mean, std::vector<double>& std) {
      if (!root.is_object() || !root.contains(key) || !root[key].is_object()) fail(key, ": expected an object {\"mean\": [...], \"std\": [...]}");
      const json& g = root[key];
      if (!g.contains("mean")) fail(key, ".mean: missing");
      if (!g.contains("std")) fail(key, ".std: missing");
      mean = number_array(g["mean"], std::string(key) + ".mean", size_t(size), false);
      std = number_array(g["std"], std::string(key) + ".std", size_t(size), true);
    };
    group("state", state_dim, s.state_mean, s.state_std);
    group("action", action_dim, s.action_mean, s.action_std);
    if (root.contains("gate")) s.gate = parse_gate(root["gate"], action_dim);
    return s;
  });
}

void check_tensor_set(const std::map<std::string, Shape>& required, const std::map<std::string, ProvidedTensor>& provided,
                      const std::string& what) {
  std::vector<std::string> missing, misshapen, unused;
  for (const auto& [name, shape] : required) {
    auto it = provided.find(name);
    if (it == provided.end()) missing.push_back(name + " " + shape_str(shape));
    else if (it->second.shape != shape)
      misshapen.push_back(name + " in " + it->second.file + ": " + shape_str(it->second.shape) + ", expected " + shape_str(shape));
  }
  for (const auto& [name, p] : provided)
    if (!required.count(name)) unused.push_back(name + " " + shape_str(p.shape) + " in " + p.file);
  if (missing.empty() && misshapen.empty() && unused.empty()) return;
  std::string message = what + ": the tensors do not match the model";
  auto list = [&](const char* label, const std::vector<std::string>& names) {
    if (names.empty()) return;
    message += cat("\n  ", label, " (", names.size(), "):");
    for (size_t i = 0; i < names.size() && i < 20; ++i) message += "\n    " + names[i];
    if (names.size() > 20) message += cat("\n    ... and ", names.size() - 20, " more");
  };
  list("missing", missing);
  list("misshapen", misshapen);
  list("unused", unused);
  throw Error(message);
}

TensorMap Export::all_weights() const {
  TensorMap all = weights;
  for (const auto& [name, t] : scheduler_weights) all[name] = t;
  return all;
}

ModelGraphs Export::student_graphs() const { return build_fastwam(config, FastWamOptions{lora, true}); }
ModelGraphs Export::teacher_graphs() const { return build_fastwam(config, FastWamOptions{{}, false}); }

Export load_export(const fs::path& dir) {
  if (!fs::is_directory(dir)) fail(dir.string(), ": not a directory");
  // Every file opened below must be a regular file inside the export directory, symbolic links included
  // (importer/confined_path.h); the shard names an HF index gives are checked as the index is read.
  for (const char* name : {"config.json", "model.safetensors", "model.safetensors.index.json", "adapter/adapter_config.json",
                           "adapter/adapter_model.safetensors", "scheduler.safetensors", "stats.json"})
    confined_path(dir, name);
  Export ex;
  ex.dir = dir;
  require_file(dir / "config.json", "the model config");
  ex.config = read_config(dir / "config.json");
  const ModelConfig& c = ex.config;

  // Base weights: one file or HF shards, names mapped to canonical.
  WeightStore store = fs::exists(dir / "model.safetensors.index.json")
                          ? WeightStore::open_index(dir / "model.safetensors.index.json")
                          : (require_file(dir / "model.safetensors", "the base weights"), WeightStore::open_file(dir / "model.safetensors"));
  for (const auto& f : store.files()) ex.weight_files.push_back(f.path());
  std::map<std::string, ProvidedTensor> provided;
  std::map<std::string, std::string> source_name;
  int renamed = 0;
  for (const std::string& name : store.names()) {
    const std::string canonical = fastwam_canonical_name(name);
    const std::string file = store.file_of(name).string();
    if (auto it = source_name.find(canonical); it != source_name.end())
      fail(file, ": tensors '", it->second, "' and '", name, "' are the same parameter (", canonical, ") under two names");
    source_name[canonical] = name;
    renamed += canonical != name;
    Tensor t = store.tensor(name);
    check_float(t, name, file);
    provided[canonical] = {t.shape(), file};
    ex.weights[canonical] = t;
  }
  ex.weight_naming = renamed == 0 ? "fastwam" : "diffusers";

  // What the base graphs need; what the base files lack must come from the adapter's modules_to_save.
  const ModelGraphs base = build_fastwam(c, FastWamOptions{{}, c.has_interval});
  const auto required = weights_of({&base.prologue, &base.step});
  AdapterTargets targets;
  for (const Graph* g : {&base.prologue, &base.step})
    for (const Node& n : g->nodes()) {
      if (n.op != Op::Linear) continue;
      const Value& w = g->value(n.inputs[1]);
      const std::string suffix = ".weight";
      if (w.role == Role::Weight && w.shape.size() == 2 && w.name.size() > suffix.size() &&
          w.name.compare(w.name.size() - suffix.size(), suffix.size(), suffix) == 0)
        targets.projections[w.name.substr(0, w.name.size() - suffix.size())] = w.shape;
    }
  for (const auto& [name, shape] : required)
    if (!provided.count(name)) targets.saved[name] = shape;

  // The LoRA adapter is optional (a plain teacher has none); a directory that is there must be complete.
  if (fs::exists(dir / "adapter")) {
    require_file(dir / "adapter" / "adapter_model.safetensors", "the LoRA adapter");  // read_adapter names a missing config
    load_adapter(ex, dir, targets, provided);
  }
  check_tensor_set(required, provided, dir.string());

  // Scheduler: with the config's scheduler section, and only then.
  if (c.has_scheduler) {
    require_file(dir / "scheduler.safetensors", "the risk-benefit scheduler");
    const SafetensorsFile sched = SafetensorsFile::open(dir / "scheduler.safetensors");
    std::map<std::string, ProvidedTensor> sched_provided;
    for (const auto& e : sched.entries()) {
      Tensor t = sched.tensor(e.name);
      check_float(t, e.name, sched.path().string());
      sched_provided[e.name] = {e.shape, sched.path().string()};
      ex.scheduler_weights[e.name] = t;
    }
    check_tensor_set(weights_of({&base.scheduler}), sched_provided, sched.path().string());
    for (const auto& [name, t] : ex.scheduler_weights)
      if (ex.weights.count(name)) fail(sched.path().string(), ": tensor '", name, "' has the name of a model weight");
  } else if (fs::exists(dir / "scheduler.safetensors")) {
    fail((dir / "scheduler.safetensors").string(), ": present, but config.json has no scheduler section (a model without a "
         "scheduler has neither; add the section or remove the file)");
  }

  require_file(dir / "stats.json", "the normalization statistics");
  ex.stats = parse_stats(read_text_file(dir / "stats.json"), (dir / "stats.json").string(), c.proprio_dim, c.action.action_dim);
  return ex;
}

}  // namespace wam
