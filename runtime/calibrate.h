// The thresholds of eq:risk_threshold from offline labels (docs/labels.md, "wam calibrate"): per modality m,
// tau_easy_m and tau_hard_m are percentiles of the labels' S_{K,m} pooled over every sample and budget.
// The defaults are the paper's choices (Sec. "Experiment"): the 10th / 20th percentiles for video, the 20th /
// 80th for actions.
#pragma once

#include <filesystem>
#include <map>
#include <optional>
#include <string>
#include <vector>

#include "graph/model_config.h"
#include "runtime/label_file.h"

namespace wam {

struct Percentiles {
  double easy = 0, hard = 0;  // in [0, 100]
};

// The paper's percentiles for a modality: "video" 10 / 20, any other (the actions) 20 / 80.
Percentiles paper_percentiles(const std::string& modality);

// The p-th percentile (0..100) with linear interpolation between order statistics (numpy's default).
double percentile(std::vector<double> values, double p);

// tau per modality of the labels' run; `override_percentiles`, if given, for every modality.
std::map<std::string, Thresholds> calibrate_thresholds(const LabelTable& labels, const std::optional<Percentiles>& override_percentiles = {});

// Writes `thresholds` into EXPORT/config.json, every other field kept as it is and in its order, atomically,
// after checking the result as the importer reads it. The export must have a scheduler whose modalities and
// budgets are the labels'. Returns the config's previous thresholds (none for a model without a scheduler).
//
// With `scheduler` (a trained scheduler.safetensors: scripts/train-scheduler, whose __metadata__ `scheduler` is
// its config section), it is installed too: its tensors are checked against the scheduler graph of the new
// config, copied to EXPORT/scheduler.safetensors, then config.json gets its section and the thresholds; each
// file is replaced atomically (a process killed between the two leaves the new scheduler beside the old
// config, which the importer refuses or reads with the old thresholds; running calibrate again completes it).
// This is how a model without a scheduler (a teacher-only export) gets one.
std::map<std::string, Thresholds> write_thresholds(const std::filesystem::path& export_dir, const LabelTable& labels,
                                                   const std::map<std::string, Thresholds>& thresholds,
                                                   const std::filesystem::path& scheduler = {});

}  // namespace wam
