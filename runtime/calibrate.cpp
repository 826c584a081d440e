#include "runtime/calibrate.h"

#include <algorithm>
#include <cmath>
#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>

#include "base/atomic_file.h"
#include "base/error.h"
#include "base/text_file.h"
#include "importer/config.h"
#include "importer/export.h"
#include "importer/safetensors.h"

namespace wam {

namespace fs = std::filesystem;


Percentiles paper_percentiles(const std::string& modality) {
  if (modality == "video") return {10, 20};
  return {20, 80};
}

double percentile(std::vector<double> values, double p) {
  if (values.empty()) fail("percentile of no values");
  if (!(p >= 0 && p <= 100)) fail("percentile ", p, ": expected a number in [0, 100]");
  std::sort(values.begin(), values.end());
  const double at = p / 100.0 * double(values.size() - 1);
  const size_t below = size_t(std::floor(at));
  const size_t above = std::min(below + 1, values.size() - 1);
  return values[below] + (at - double(below)) * (values[above] - values[below]);
}

std::map<std::string, Thresholds> calibrate_thresholds(const LabelTable& labels, const std::optional<Percentiles>& override_percentiles) {
  const size_t m = labels.run.modalities.size();
  if (labels.rows == 0) fail("calibrate: the label file has no samples");
  const LabelTable::Column& benefit = labels.column("benefit");
  const float* s = reinterpret_cast<const float*>(benefit.data.data());
  const size_t values = benefit.data.size() / sizeof(float);
  std::map<std::string, Thresholds> out;
  for (size_t k = 0; k < m; ++k) {
    const std::string& modality = labels.run.modalities[k];
    const Percentiles p = override_percentiles.value_or(paper_percentiles(modality));
    if (!(p.easy <= p.hard)) fail("calibrate: the easy percentile (", p.easy, ") is above the hard one (", p.hard, ")");
    std::vector<double> pooled;
    for (size_t i = k; i < values; i += m) pooled.push_back(s[i]);
    out[modality] = {percentile(pooled, p.easy), percentile(pooled, p.hard)};
  }
  return out;
}

std::map<std::string, Thresholds> write_thresholds(const fs::path& export_dir, const LabelTable& labels,
                                                   const std::map<std::string, Thresholds>& thresholds, const fs::path& scheduler) {
  using json = nlohmann::ordered_json;
  const fs::path path = export_dir / "config.json";
  if (!fs::is_directory(export_dir)) fail(export_dir.string(), ": no such export directory");
  const std::string text = read_text_file(path);
  const ModelConfig config = with_context(path.string(), [&] { return parse_config(text); });
  json j = json::parse(text);
  if (!scheduler.empty()) {
    // The trained scheduler's own section, then its tensors against the graph that section builds.
    const SafetensorsFile file = SafetensorsFile::open(scheduler);
    auto it = file.metadata().find("scheduler");
    if (it == file.metadata().end())
      fail(scheduler.string(), ": __metadata__ has no 'scheduler' (its config.json section, which scripts/train-scheduler writes)");
    j["scheduler"] = with_context(scheduler.string() + ": __metadata__ scheduler", [&] {
      try {
        return json::parse(it->second);
      } catch (const json::exception& e) {
        fail("not JSON (", e.what(), ")");
      }
    });
  } else if (!config.has_scheduler) {
    fail(path.string(), ": has no scheduler section, so no thresholds (train one with scripts/train-scheduler and install it with "
         "--scheduler FILE; docs/labels.md)");
  }
  for (const auto& [modality, t] : thresholds) j["thresholds"][modality] = {{"easy", t.easy}, {"hard", t.hard}};
  const std::string updated = j.dump(2) + "\n";
  const ModelConfig next = with_context(path.string() + " (with the new " + (scheduler.empty() ? "thresholds)" : "scheduler and thresholds)"),
                                        [&] { return parse_config(updated); });
  if (next.scheduler.modalities != labels.run.modalities)
    fail(path.string(), ": scheduler.modalities are not the labels' (", labels.run.modalities.size(), " modalities, the first ",
         labels.run.modalities.front(), ")");
  if (next.budgets != labels.run.budgets) fail(path.string(), ": budgets are not those the labels were computed for");
  if (!scheduler.empty()) {
    const SafetensorsFile file = SafetensorsFile::open(scheduler);
    const Graph g = build_fastwam(next, {}).scheduler;
    std::map<std::string, Shape> required;
    for (ValueId id : g.weights()) required[g.value(id).name] = g.value(id).shape;
    std::map<std::string, ProvidedTensor> provided;
    for (const SafetensorsEntry& e : file.entries()) provided[e.name] = {e.shape, scheduler.filename().string()};
    check_tensor_set(required, provided, scheduler.string());
    for (const SafetensorsEntry& e : file.entries())
      if (e.dtype != DType::F32 && e.dtype != DType::BF16 && e.dtype != DType::F16)
        fail(scheduler.string(), ": tensor '", e.name, "': dtype ", dtype_name(e.dtype), " (expected F32, BF16 or F16)");
    write_file_atomically(export_dir / "scheduler.safetensors", read_text_file(scheduler));
  }
  write_file_atomically(path, updated);
  return config.thresholds;
}

}  // namespace wam
