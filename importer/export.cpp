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

// fastwam's base files: FastWAM or diffusers names, each parameter under one name only.
void map_fastwam_names(Export& ex, const WeightStore& store, std::map<std::string, ProvidedTensor>& provided) {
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
}

// motus's base files (importer/name_map.h motus_name): canonical names are taken; an alias stands for its
// canonical tensor when the files lack that, and is otherwise left out once its dtype and shape are seen to be
// the same; the VLM and the fork's unused embeddings are left out. Everything left out is in ex.ignored.
void map_motus_names(Export& ex, const WeightStore& store, std::map<std::string, ProvidedTensor>& provided) {
  auto ignore = [&](const std::string& rule, const std::string& name, const Tensor& t) {
    auto it = std::find_if(ex.ignored.begin(), ex.ignored.end(), [&](const IgnoredTensors& g) { return g.rule == rule; });
    if (it == ex.ignored.end()) it = ex.ignored.insert(ex.ignored.end(), IgnoredTensors{rule, 0, 0, name});
    ++it->tensors;
    it->elements += t.numel();
  };
  // Canonical names first, so that where both are in the files the alias is the one left out.
  std::vector<std::string> names = store.names();
  std::stable_partition(names.begin(), names.end(), [](const std::string& n) { return motus_name(n).kind == MotusName::Kind::weight; });
  std::map<std::string, std::string> source_name;  // canonical name -> the files' name it was taken from
  for (const std::string& name : names) {
    const MotusName m = motus_name(name);
    const std::string file = store.file_of(name).string();
    const Tensor t = store.tensor(name);
    if (m.kind == MotusName::Kind::ignored) {
      ignore(m.rule, name, t);
      continue;
    }
    if (auto it = source_name.find(m.canonical); it != source_name.end()) {
      const Tensor& kept = ex.weights.at(m.canonical);
      if (kept.shape() != t.shape() || kept.dtype() != t.dtype())
        fail(file, ": tensor '", name, "' (", m.rule, ") repeats '", it->second, "' but is ", dtype_name(t.dtype()), " ",
             shape_str(t.shape()), " where that is ", dtype_name(kept.dtype()), " ", shape_str(kept.shape()));
      ignore(m.rule, name, t);
      continue;
    }
    check_float(t, name, file);
    source_name[m.canonical] = name;
    provided[m.canonical] = {t.shape(), file};
    ex.weights[m.canonical] = t;
  }
  ex.weight_naming = "motus";
}

// Each of motus's three experts must be there, with as many blocks as config.json says (a clearer error than the
// tensor lists check_tensor_set would give for a missing expert or a layer count that does not match).
void check_motus_experts(const ModelConfig& c, const std::map<std::string, ProvidedTensor>& provided, const std::string& files) {
  for (const auto& [prefix, section] : motus_experts()) {
    const int64_t layers = section == "video" ? c.video.num_layers : section == "action" ? c.action.num_layers : c.und.num_layers;
    const std::string blocks = prefix + ".blocks.";
    bool any = false;
    int64_t last = -1;
    for (auto it = provided.lower_bound(prefix + "."); it != provided.end() && it->first.compare(0, prefix.size() + 1, prefix + ".") == 0; ++it) {
      any = true;
      if (it->first.compare(0, blocks.size(), blocks) != 0) continue;
      const std::string rest = it->first.substr(blocks.size());
      const size_t dot = rest.find('.');
      if (dot == 0 || dot == std::string::npos || rest.find_first_not_of("0123456789") < dot || dot > 4) continue;
      last = std::max(last, int64_t(std::stoll(rest.substr(0, dot))));
    }
    if (!any)
      fail(files, ": no tensor of the ", section, " expert (", prefix, ".*): a motus model needs its three experts, video, action and und");
    if (last < 0) fail(files, ": the ", section, " expert has no block (", blocks, "*), but config.json's ", section, ".num_layers is ", layers);
    if (last + 1 != layers)
      fail(files, ": the ", section, " expert has blocks ", blocks, "0 to ", last, " (", last + 1, " layers), but config.json's ",
           section, ".num_layers is ", layers);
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

NormStats parse_motus_stats(const std::string& text, const std::string& label, int64_t state_dim, int64_t action_dim) {
  json root;
  root = with_context(label, [&] { return parse_strict_json(text, "field"); });
  return with_context(label, [&] {
    if (!root.is_object()) fail("expected an object {\"normalization\": \"none\" | \"min_max\", ...}");
    for (const auto& item : root.items())
      if (item.key() != "normalization" && item.key() != "min" && item.key() != "max")
        fail(item.key(), ": unknown field (expected normalization, min, max)");
    if (!root.contains("normalization")) fail("normalization: missing (\"none\" or \"min_max\")");
    const json& mode = root["normalization"];
    NormStats s;
    if (mode == "none") {
      s.mode = Normalization::none;
      for (const char* key : {"min", "max"})
        if (root.contains(key)) fail(key, ": given with normalization \"none\"");
      return s;
    }
    if (mode != "min_max") fail("normalization: expected \"none\" or \"min_max\", got ", mode.dump());
    s.mode = Normalization::min_max;
    if (state_dim != action_dim)
      fail("normalization: one min / max serves state and action, so context.proprio_dim (", state_dim,
           ") must equal action.action_dim (", action_dim, ")");
    for (const char* key : {"min", "max"})
      if (!root.contains(key)) fail(key, ": missing");
    s.min = number_array(root["min"], "min", size_t(state_dim), false);
    s.max = number_array(root["max"], "max", size_t(state_dim), false);
    for (size_t i = 0; i < s.min.size(); ++i)
      if (!(s.max[i] > s.min[i]))
        fail("max[", i, "]: ", s.max[i], " is not above min[", i, "] = ", s.min[i], " (state_n = (state - min) / (max - min))");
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

ModelGraphs Export::student_graphs() const {
  return config.family == "motus" ? build_motus(config) : build_fastwam(config, FastWamOptions{lora, true});
}
ModelGraphs Export::teacher_graphs() const {
  return config.family == "motus" ? build_motus(config) : build_fastwam(config, FastWamOptions{{}, false});
}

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
  const bool motus = c.family == "motus";
  if (motus) {
    map_motus_names(ex, store, provided);
    check_motus_experts(c, provided, store.files().size() == 1 ? store.files()[0].path().string()
                                                               : (dir / "model.safetensors.index.json").string());
  } else {
    map_fastwam_names(ex, store, provided);
  }

  // What the base graphs need; what the base files lack must come from the adapter's modules_to_save.
  const ModelGraphs base = motus ? build_motus(c) : build_fastwam(c, FastWamOptions{{}, c.has_interval});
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
  if (motus && fs::exists(dir / "adapter"))
    fail((dir / "adapter").string(), ": LoRA adapters are not built for family motus yet (issue 22: upstream's bare "
         "lora_A / lora_B parameters and PEFT names)");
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
  const std::string stats_text = read_text_file(dir / "stats.json"), stats_label = (dir / "stats.json").string();
  ex.stats = motus ? parse_motus_stats(stats_text, stats_label, c.proprio_dim, c.action.action_dim)
                   : parse_stats(stats_text, stats_label, c.proprio_dim, c.action.action_dim);
  return ex;
}

}  // namespace wam
