// `wam calibrate EXPORT --labels LABELS`: the thresholds tau_easy / tau_hard of eq:risk_threshold from the
// percentiles of the labels' benefits, written into the export's config.json (runtime/calibrate.h).
#include <iostream>
#include <nlohmann/json.hpp>
#include <optional>

#include "base/error.h"
#include "runtime/calibrate.h"
#include "tools/commands.h"

namespace wam {

Command add_calibrate_command(CLI::App& app) {
  auto* cmd = app.add_subcommand("calibrate", "write an export's thresholds tau_easy / tau_hard from the percentiles of a label file's benefits");
  struct Args {
    std::string model, labels, scheduler;
    double easy = -1, hard = -1;
    bool json = false;
  };
  auto a = std::make_shared<Args>();
  cmd->add_option("export", a->model, "export directory whose config.json gets the thresholds")->required();
  cmd->add_option("--labels", a->labels, "label file (wam label, wam label merge) of the training set")->required();
  CLI::Option* easy = cmd->add_option("--easy-percentile", a->easy, "percentile (0-100) of S for tau_easy, every modality (default: the paper's, 20 for actions)");
  CLI::Option* hard = cmd->add_option("--hard-percentile", a->hard, "percentile (0-100) of S for tau_hard, every modality (default: the paper's, 80 for actions)");
  cmd->add_option("--scheduler", a->scheduler, "also install this trained scheduler (scripts/train-scheduler's output) as the "
                                               "export's scheduler.safetensors, with its config.json section");
  cmd->add_flag("--json", a->json, "print a JSON summary");
  return {cmd, [a, easy, hard] {
    if (bool(easy->count()) != bool(hard->count())) fail("--easy-percentile and --hard-percentile come together");
    std::optional<Percentiles> given;
    if (easy->count()) {
      for (double p : {a->easy, a->hard})
        if (!(p >= 0 && p <= 100)) fail("--easy-percentile / --hard-percentile: expected numbers in [0, 100], got ", p);
      given = Percentiles{a->easy, a->hard};
    }
    const LabelTable labels = read_label_file(a->labels);
    const std::map<std::string, Thresholds> thresholds = calibrate_thresholds(labels, given);
    const std::map<std::string, Thresholds> before = write_thresholds(a->model, labels, thresholds, a->scheduler);
    if (a->json) {
      nlohmann::json j = {{"export", a->model}, {"labels", a->labels}, {"samples", labels.rows}, {"scheduler", a->scheduler}};
      for (const auto& [m, t] : thresholds) {
        const Percentiles p = given.value_or(paper_percentiles(m));
        j["thresholds"][m] = {{"easy", t.easy}, {"hard", t.hard}, {"easy_percentile", p.easy}, {"hard_percentile", p.hard}};
        if (before.count(m)) j["previous"][m] = {{"easy", before.at(m).easy}, {"hard", before.at(m).hard}};
      }
      std::cout << j.dump(2) << "\n";
      return 0;
    }
    for (const auto& [m, t] : thresholds) {
      const Percentiles p = given.value_or(paper_percentiles(m));
      std::cout << m << ": easy " << t.easy << " (percentile " << p.easy << "), hard " << t.hard << " (percentile " << p.hard << ")";
      if (before.count(m)) std::cout << "; were " << before.at(m).easy << " and " << before.at(m).hard;
      std::cout << "\n";
    }
    if (!a->scheduler.empty()) std::cout << "installed " << a->scheduler << " as " << a->model << "/scheduler.safetensors\n";
    std::cout << "wrote the thresholds of " << labels.rows << " samples' labels to " << a->model << "/config.json\n";
    return 0;
  }};
}

}  // namespace wam
