#include "importer/lora.h"

#include <algorithm>
#include <cctype>
#include <cmath>
#include <cstdint>
#include <fstream>
#include <limits>
#include <nlohmann/json.hpp>
#include <optional>
#include <regex>
#include <set>
#include <sstream>
#include <utility>

#include "base/error.h"
#include "base/text_file.h"
#include "importer/strict_json.h"
#include "importer/safetensors.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;

std::string shown(const json& v) {
  std::string text = v.dump();
  return text.size() > 60 ? text.substr(0, 57) + "..." : text;
}

std::string quoted(const std::string& text) { return cat('"', text, '"'); }

bool ends_with(const std::string& text, const std::string& suffix) {
  return text.size() >= suffix.size() && text.compare(text.size() - suffix.size(), suffix.size(), suffix) == 0;
}

bool starts_with(const std::string& text, const std::string& prefix) { return text.rfind(prefix, 0) == 0; }

// PEFT matches a target_modules string with Python's re.fullmatch. libstdc++'s default executor backtracks,
// so "(.*)*z" took exponential time on a module path, and its recursive compiler overflowed the stack on a
// pattern nested 20,000 deep (found by fuzz/export_fuzz.cpp). Patterns are therefore limited in length and in
// counted repetition, and run on libstdc++'s polynomial executor (regex_constants::__polynomial: time linear
// in the path for a given pattern; back-references, which need backtracking, are refused).
constexpr size_t kMaxPatternLength = 1024;
constexpr long kMaxRepeat = 64;

std::regex compile_target_regex(const std::string& pattern) {
  return std::regex(pattern, std::regex::ECMAScript | std::regex_constants::__polynomial);
}

void check_pattern_size(const std::string& pattern, const std::string& label) {
  if (pattern.size() > kMaxPatternLength)
    fail(label, ": target_modules: the regular expression has ", pattern.size(), " characters, more than ", kMaxPatternLength);
  for (size_t i = 0; i < pattern.size(); ++i) {
    if (pattern[i] == '\\') {
      ++i;
      continue;
    }
    if (pattern[i] != '{') continue;
    // A counted repetition {n}, {n,} or {n,m}: each count at most kMaxRepeat (the automaton grows with it).
    for (size_t j = i + 1; j < pattern.size() && (std::isdigit(static_cast<unsigned char>(pattern[j])) || pattern[j] == ','); ++j) {
      if (!std::isdigit(static_cast<unsigned char>(pattern[j]))) continue;
      size_t end = j;
      while (end < pattern.size() && std::isdigit(static_cast<unsigned char>(pattern[end]))) ++end;
      if (end - j > 3 || std::stol(pattern.substr(j, end - j)) > kMaxRepeat)
        fail(label, ": target_modules: the repetition count ", pattern.substr(j, end - j), " exceeds ", kMaxRepeat);
      j = end - 1;
    }
  }
}

std::vector<std::string> string_list(const json& v, const std::string& label, const std::string& key) {
  if (!v.is_array()) fail(label, ": ", key, ": expected a list of strings, got ", shown(v));
  std::vector<std::string> out;
  for (size_t i = 0; i < v.size(); ++i) {
    if (!v[i].is_string() || v[i].get<std::string>().empty())
      fail(label, ": ", key, "[", i, "]: expected a non-empty string, got ", shown(v[i]));
    out.push_back(v[i].get<std::string>());
  }
  return out;
}

// PEFT's rank_pattern / alpha_pattern: per-module overrides this importer does not implement.
void reject_pattern(const json& j, const std::string& label, const std::string& key, const std::string& what) {
  if (!j.contains(key) || j.at(key).is_null()) return;
  const json& v = j.at(key);
  if (!v.is_object()) fail(label, ": ", key, ": expected an object, got ", shown(v));
  if (!v.empty())
    fail(label, ": ", key, ": per-module ", what, " (PEFT ", key, ") are not supported; got ", shown(v),
         " (export the adapter with one ", what == "ranks" ? "r" : "lora_alpha", " for all modules)");
}

// PEFT's list semantics: an entry matches a module path equal to it or ending with "." + entry.
bool suffix_match(const std::string& path, const std::string& entry) {
  return path == entry || ends_with(path, "." + entry);
}

// modules_to_save names modules; a saved tensor is covered when one of its enclosing module paths matches.
bool saved_covers(const AdapterConfig& c, const std::string& tensor_name) {
  for (size_t dot = tensor_name.find('.'); dot != std::string::npos; dot = tensor_name.find('.', dot + 1)) {
    const std::string module = tensor_name.substr(0, dot);
    for (const std::string& entry : c.modules_to_save)
      if (suffix_match(module, entry)) return true;
  }
  return false;
}

enum class Part { Down, Up, Alpha, Bias };

const char* part_label(Part part) {
  switch (part) {
    case Part::Down: return "down (A)";
    case Part::Up: return "up (B)";
    case Part::Alpha: return "alpha";
    case Part::Bias: return "bias delta";
  }
  return "";
}

struct Naming {
  const char* name;
  const char* prefix;
  std::vector<std::pair<std::string, Part>> suffixes;
};

const std::vector<Naming>& namings() {
  static const std::vector<Naming> all = [] {
    const std::vector<std::pair<std::string, Part>> peft = {
        {".lora_A.weight", Part::Down}, {".lora_B.weight", Part::Up}, {".lora_B.bias", Part::Bias}};
    const std::vector<std::pair<std::string, Part>> comfy = {{".lora_down.weight", Part::Down},
                                                             {".lora_up.weight", Part::Up},
                                                             {".alpha", Part::Alpha},
                                                             {".diff_b", Part::Bias}};
    return std::vector<Naming>{{"peft", "base_model.model.", peft},
                               {"diffusers", "transformer.", peft},
                               {"comfyui", "diffusion_model.", comfy},
                               {"kohya", "lora_unet_", comfy}};
  }();
  return all;
}

const Naming* naming_of(const std::string& key) {
  for (const Naming& n : namings())
    if (starts_with(key, n.prefix)) return &n;
  return nullptr;
}

// The keys of one adapted projection, and the module path as the file writes it (without the prefix).
struct Slots {
  std::string written;
  std::map<Part, std::string> keys;
};

std::string list_keys(const std::vector<std::string>& keys) {
  constexpr size_t kShown = 20;
  std::string out;
  for (size_t i = 0; i < keys.size() && i < kShown; ++i) out += cat(i ? ", " : "", quoted(keys[i]));
  if (keys.size() > kShown) out += cat(" ... and ", keys.size() - kShown, " more");
  return out;
}

bool is_scalar(const Shape& shape) { return shape.empty() || (shape.size() == 1 && shape[0] == 1); }

}  // namespace

AdapterConfig parse_adapter_config(const std::string& text, const std::string& label) {
  json j;
  j = with_context(label, [&] { return parse_strict_json(text, "field"); });
  if (!j.is_object()) fail(label, ": expected a JSON object, got ", shown(j));
  auto get = [&](const std::string& key) -> const json& {
    if (!j.contains(key)) fail(label, ": ", key, ": missing");
    return j.at(key);
  };
  auto present = [&](const std::string& key) { return j.contains(key) && !j.at(key).is_null(); };

  AdapterConfig c;

  const json& type = get("peft_type");
  if (!type.is_string()) fail(label, ": peft_type: expected a string, got ", shown(type));
  if (type.get<std::string>() != "LORA")
    fail(label, ": peft_type: expected \"LORA\" (only LoRA adapters are supported), got ", shown(type));
  c.peft_type = "LORA";

  const json& r = get("r");
  const bool r_ok = r.is_number_integer() &&
                    !(r.is_number_unsigned() && r.get<uint64_t>() > uint64_t(std::numeric_limits<int64_t>::max())) &&
                    r.get<int64_t>() > 0;
  if (!r_ok) fail(label, ": r: expected a positive integer, got ", shown(r));
  c.r = r.get<int64_t>();

  const json& alpha = get("lora_alpha");
  if (!alpha.is_number() || !std::isfinite(alpha.get<double>()) || alpha.get<double>() <= 0)
    fail(label, ": lora_alpha: expected a positive number, got ", shown(alpha));
  c.lora_alpha = alpha.get<double>();

  if (present("use_rslora")) {
    const json& v = j.at("use_rslora");
    if (!v.is_boolean()) fail(label, ": use_rslora: expected true or false, got ", shown(v));
    c.use_rslora = v.get<bool>();
  }
  if (present("use_dora")) {
    const json& v = j.at("use_dora");
    if (!v.is_boolean()) fail(label, ": use_dora: expected true or false, got ", shown(v));
    if (v.get<bool>()) fail(label, ": use_dora: DoRA adapters are not supported (expected false)");
  }

  const json& targets = get("target_modules");
  if (targets.is_string()) {
    const std::string pattern = targets.get<std::string>();
    if (pattern.empty()) fail(label, ": target_modules: expected a non-empty string, got \"\"");
    c.target_modules_is_regex = true;
    if (pattern != "all-linear") {
      check_pattern_size(pattern, label);
      try {
        c.target_regex = std::make_shared<const std::regex>(compile_target_regex(pattern));
      } catch (const std::regex_error& e) {
        fail(label, ": target_modules: invalid regular expression ", shown(targets), ": ", e.what());
      }
    }
    c.target_modules = {pattern};
  } else if (targets.is_array()) {
    c.target_modules = string_list(targets, label, "target_modules");
  } else {
    fail(label, ": target_modules: expected a list of strings or a string, got ", shown(targets));
  }

  if (present("modules_to_save")) c.modules_to_save = string_list(j.at("modules_to_save"), label, "modules_to_save");

  reject_pattern(j, label, "rank_pattern", "ranks");
  reject_pattern(j, label, "alpha_pattern", "alphas");
  return c;
}

Adapter read_adapter(const std::filesystem::path& adapter_dir, const AdapterTargets& targets,
                     std::string (*canonical)(const std::string&)) {
  auto to_canonical = [&](const std::string& name) { return canonical ? canonical(name) : name; };
  const fs::path config_path = adapter_dir / "adapter_config.json";
  const fs::path model_path = adapter_dir / "adapter_model.safetensors";
  const std::string config_label = config_path.string();
  const std::string where = model_path.string();

  std::optional<AdapterConfig> config;
  if (fs::exists(config_path)) config = parse_adapter_config(read_text_file(config_path), config_label);
  if (!fs::exists(model_path)) fail(where, ": missing (the adapter's weights)");
  const SafetensorsFile file = SafetensorsFile::open(model_path);
  if (file.entries().empty()) fail(where, ": holds no tensors");

  // Detection: every key's prefix names its naming; one file uses one naming.
  std::map<std::string, std::pair<size_t, std::string>> seen;  // naming -> (count, first key)
  for (const SafetensorsEntry& e : file.entries())
    if (const Naming* n = naming_of(e.name)) {
      auto& [count, first] = seen[n->name];
      if (count++ == 0) first = e.name;
    }
  if (seen.empty()) {
    std::vector<std::string> keys;
    for (const SafetensorsEntry& e : file.entries()) keys.push_back(e.name);
    std::sort(keys.begin(), keys.end());
    fail(where, ": no key uses a known adapter naming (prefixes base_model.model., transformer., diffusion_model., "
                "lora_unet_): ", list_keys(keys));
  }
  if (seen.size() > 1) {
    std::string parts;
    for (const auto& [name, info] : seen)
      parts += cat(parts.empty() ? "" : ", ", info.first, " key", info.first == 1 ? "" : "s", " in the ", name,
                   " naming (e.g. ", quoted(info.second), ")");
    fail(where, ": mixes adapter namings: ", parts, "; one file must use one naming");
  }
  const Naming& naming = *naming_of(seen.begin()->second.second);
  const std::string prefix = naming.prefix;
  const bool kohya = naming.name == std::string("kohya");
  if (!config && (naming.name == std::string("peft") || naming.name == std::string("diffusers")))
    fail(config_label, ": missing; the ", naming.name, " naming requires adapter_config.json");

  // kohya writes module paths with '.' replaced by '_', which is ambiguous (self_attn); resolve by matching
  // the targets' paths written the same way.
  std::map<std::string, std::vector<std::string>> kohya_paths;
  if (kohya)
    for (const auto& [projection, shape] : targets.projections) {
      std::string flat = projection;
      std::replace(flat.begin(), flat.end(), '.', '_');
      kohya_paths[flat].push_back(projection);
    }

  std::map<std::string, Slots> slots;             // projection -> its keys
  std::map<std::string, std::string> saved_keys;  // canonical saved name -> key
  std::vector<std::string> unmatched;
  for (const SafetensorsEntry& e : file.entries()) {
    const std::string& key = e.name;
    if (!starts_with(key, prefix)) {
      unmatched.push_back(key);
      continue;
    }
    const std::string rest = key.substr(prefix.size());
    bool matched = false;
    for (const auto& [suffix, part] : naming.suffixes) {
      if (!ends_with(rest, suffix) || rest.size() == suffix.size()) continue;
      const std::string written = rest.substr(0, rest.size() - suffix.size());
      std::string projection;
      if (kohya) {
        const auto it = kohya_paths.find(written);
        if (it == kohya_paths.end()) continue;
        if (it->second.size() > 1) {
          std::string candidates;
          for (const std::string& p : it->second) candidates += cat(candidates.empty() ? "" : ", ", quoted(p));
          fail(where, ": ", quoted(key), ": the kohya module path ", quoted(written),
               " is ambiguous; it matches the projections ", candidates);
        }
        projection = it->second.front();
      } else {
        projection = to_canonical(written);
        if (!targets.projections.count(projection)) continue;
      }
      Slots& s = slots[projection];
      const auto [it, inserted] = s.keys.emplace(part, key);
      if (!inserted)
        fail(where, ": keys ", quoted(it->second), " and ", quoted(key), " both give the ", part_label(part),
             " of projection ", quoted(projection));
      if (s.written.empty()) s.written = written;
      matched = true;
      break;
    }
    if (!matched && !kohya) {
      const std::string name = to_canonical(rest);
      if (targets.saved.count(name)) {
        const auto [it, inserted] = saved_keys.emplace(name, key);
        if (!inserted)
          fail(where, ": keys ", quoted(it->second), " and ", quoted(key), " both give the saved tensor ",
               quoted(name));
        matched = true;
      }
    }
    if (!matched) unmatched.push_back(key);
  }
  if (!unmatched.empty()) {
    std::sort(unmatched.begin(), unmatched.end());
    fail(where, ": ", unmatched.size(), unmatched.size() == 1 ? " key matches" : " keys match",
         " no base projection or saved module (naming ", naming.name, "): ", list_keys(unmatched));
  }

  auto key_for = [&](const Slots& s, Part part) {
    for (const auto& [suffix, p] : naming.suffixes)
      if (p == part) return prefix + s.written + suffix;
    return std::string();
  };
  auto float_tensor = [&](const std::string& key) {
    const Tensor t = file.tensor(key);
    if (!dtype_is_float(t.dtype()))
      fail(where, ": ", quoted(key), ": expected a float dtype (F32, F16, BF16, F64), got ", dtype_name(t.dtype()));
    return t;
  };

  Adapter adapter;
  if (config) adapter.config = *config;
  adapter.naming = naming.name;
  for (const auto& [projection, s] : slots) {
    const Shape& base = targets.projections.at(projection);
    const int64_t out = base.at(0), in = base.at(1);
    const std::string any_key = s.keys.begin()->second;
    for (Part part : {Part::Down, Part::Up})
      if (!s.keys.count(part))
        fail(where, ": ", quoted(any_key), ": projection ", quoted(projection), " has no ", part_label(part),
             " tensor (expected ", quoted(key_for(s, part)), ")");
    const std::string& down_key = s.keys.at(Part::Down);
    const std::string& up_key = s.keys.at(Part::Up);
    LoraAdapter lora;
    lora.projection = projection;
    lora.down = float_tensor(down_key);
    lora.up = float_tensor(up_key);
    const std::string base_text = cat(" (base weight of ", quoted(projection), " is ", shape_str(base), ")");
    if (lora.down.rank() != 2 || lora.down.dim(0) <= 0 || lora.down.dim(1) != in)
      fail(where, ": ", quoted(down_key), ": expected shape [r, ", in, "] with r > 0, got ",
           shape_str(lora.down.shape()), base_text);
    const int64_t r = lora.down.dim(0);
    if (lora.up.rank() != 2 || lora.up.dim(0) != out || lora.up.dim(1) != r)
      fail(where, ": ", quoted(up_key), ": expected shape [", out, ", ", r, "] (rank ", r, " from ", quoted(down_key),
           "), got ", shape_str(lora.up.shape()), base_text);
    if (config && r != config->r)
      fail(where, ": ", quoted(down_key), ": rank ", r, " differs from r = ", config->r, " in ", config_label);
    // Matched against the path as written (PEFT trained on diffusers names) and the canonical one; kohya's
    // flattened path is no module path, so only the resolved projection counts there.
    if (config && !(adapter_targets_module(*config, projection) || (!kohya && adapter_targets_module(*config, s.written))))
      fail(where, ": ", quoted(down_key), ": projection ", quoted(projection), " is not covered by target_modules ",
           json(config->target_modules).dump(), " in ", config_label);

    if (s.keys.count(Part::Bias)) {
      const std::string& bias_key = s.keys.at(Part::Bias);
      lora.bias_delta = float_tensor(bias_key);
      if (lora.bias_delta.shape() != Shape{out})
        fail(where, ": ", quoted(bias_key), ": expected shape [", out, "], got ", shape_str(lora.bias_delta.shape()),
             base_text);
    }
    if (s.keys.count(Part::Alpha)) {
      const std::string& alpha_key = s.keys.at(Part::Alpha);
      const Tensor alpha = float_tensor(alpha_key);
      if (!is_scalar(alpha.shape()))
        fail(where, ": ", quoted(alpha_key), ": expected a scalar (shape [] or [1]), got ", shape_str(alpha.shape()));
      const double value = alpha.to_f64().at(0);
      if (!std::isfinite(value)) fail(where, ": ", quoted(alpha_key), ": expected a finite value, got ", value);
      lora.scale = value / double(r);
    } else if (config) {
      const double a = config->lora_alpha;
      lora.scale = config->use_rslora ? a / std::sqrt(double(r)) : a / double(r);
    } else {
      lora.scale = 1.0;
    }
    adapter.lora.push_back(std::move(lora));
  }

  for (const auto& [name, key] : saved_keys) {
    const Tensor t = float_tensor(key);
    const Shape& expected = targets.saved.at(name);
    if (t.shape() != expected)
      fail(where, ": ", quoted(key), ": expected shape ", shape_str(expected), " for the saved tensor ", quoted(name),
           ", got ", shape_str(t.shape()));
    if (config && !saved_covers(*config, name))
      fail(where, ": ", quoted(key), ": saved tensor ", quoted(name),
           " is not under a module listed in modules_to_save ", json(config->modules_to_save).dump(), " in ",
           config_label);
    adapter.saved.emplace(name, t);
  }
  // std::map iteration already sorted slots by projection.
  return adapter;
}

bool adapter_targets_module(const AdapterConfig& config, const std::string& module_path) {
  if (config.target_modules_is_regex) {
    if (config.target_modules.at(0) == "all-linear") return true;
    // Compiled once, at parse time, not once per projection (a pattern may compile to 100,000 states).
    if (!config.target_regex) fail("target_modules: the regular expression \"", config.target_modules[0], "\" was not compiled");
    return std::regex_match(module_path, *config.target_regex);  // PEFT: re.fullmatch
  }
  for (const std::string& entry : config.target_modules)
    if (suffix_match(module_path, entry)) return true;
  return false;
}

}  // namespace wam
