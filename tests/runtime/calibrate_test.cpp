// Thresholds from labels (runtime/calibrate.h): numpy's percentile, the paper's defaults, and the config.json
// edit: only the thresholds change, field order kept, refusals for models the labels do not fit.
#include "runtime/calibrate.h"

#include <gtest/gtest.h>

#include <fstream>
#include <functional>
#include <nlohmann/json.hpp>

#include "base/error.h"
#include "base/text_file.h"
#include "importer/config.h"
#include "importer/export.h"
#include "importer/safetensors.h"
#include "importer/synth.h"
#include "tests/test_util.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using testing::throws_with;

TEST(Percentile, IsNumpysLinearInterpolation) {
  // numpy.percentile([3, 1, 4, 1, 5], [0, 20, 50, 80, 100, 37.5, 62.5]) = [1, 1, 3, 4.2, 5, 2, 3.5]
  const std::vector<double> v = {3, 1, 4, 1, 5};
  EXPECT_DOUBLE_EQ(percentile(v, 0), 1);
  EXPECT_DOUBLE_EQ(percentile(v, 20), 1);
  EXPECT_DOUBLE_EQ(percentile(v, 50), 3);
  EXPECT_DOUBLE_EQ(percentile(v, 80), 4.2);
  EXPECT_DOUBLE_EQ(percentile(v, 100), 5);
  EXPECT_DOUBLE_EQ(percentile(v, 37.5), 2);
  EXPECT_DOUBLE_EQ(percentile(v, 62.5), 3.5);
  EXPECT_DOUBLE_EQ(percentile({7}, 63), 7);
  EXPECT_TRUE(throws_with([] { percentile({}, 50); }, {"no values"}));
  EXPECT_TRUE(throws_with([] { percentile({1}, 101); }, {"101", "[0, 100]"}));
}

TEST(PaperPercentiles, VideoTenTwentyActionsTwentyEighty) {
  EXPECT_DOUBLE_EQ(paper_percentiles("video").easy, 10);
  EXPECT_DOUBLE_EQ(paper_percentiles("video").hard, 20);
  EXPECT_DOUBLE_EQ(paper_percentiles("action").easy, 20);
  EXPECT_DOUBLE_EQ(paper_percentiles("action").hard, 80);
}

// Labels of 5 samples x 2 budgets whose S values are 0.0, 0.1, ..., 0.9.
LabelTable labels_for(const ModelConfig& c) {
  LabelRun run;
  run.model = R"({"sha256":"0"})";
  run.config = config_to_json(c);
  run.budgets = c.budgets;
  run.modalities = {"action"};
  run.groups = {{"state", 1}};
  run.horizon = 1;
  run.action_dim = 1;
  for (int i = 0; i < 5; ++i) run.samples.push_back(cat(i));
  LabelTable t = empty_label_table(run, {});
  for (int i = 0; i < 5; ++i) {
    SampleLabels l;
    l.features = {{0.0f}};
    l.kappa_dir = l.kappa_rel = {0.5};
    for (size_t k = 0; k < c.budgets.size(); ++k) l.benefit.push_back(0.1 * double((i * 2 + int(k)) % 10));
    append_label_row(t, i, l, Tensor::from_f32({1, 1}, {0.0f}));
  }
  return t;
}

TEST(Calibrate, ThresholdsArePercentilesOfEverySamplesBenefits) {
  ModelConfig c = preset_config("tiny");
  c.budgets = {1, 2};
  const auto t = calibrate_thresholds(labels_for(c));
  EXPECT_NEAR(t.at("action").easy, 0.18, 1e-6);  // percentile 20 of 0.0 .. 0.9
  EXPECT_NEAR(t.at("action").hard, 0.72, 1e-6);
  const auto custom = calibrate_thresholds(labels_for(c), Percentiles{0, 100});
  EXPECT_NEAR(custom.at("action").easy, 0.0, 1e-7);
  EXPECT_NEAR(custom.at("action").hard, 0.9, 1e-6);
  EXPECT_TRUE(throws_with([&] { calibrate_thresholds(labels_for(c), Percentiles{90, 10}); }, {"easy percentile", "above the hard"}));
}

class CalibrateExport : public ::testing::Test {
 protected:
  void SetUp() override {
    SynthOptions o;
    synthesize_export(tmp / "export", o);
    synthesize_export(tmp / "teacher", [] { SynthOptions t; t.teacher_only = true; return t; }());
  }
  testing::TempDir tmp;
};

TEST_F(CalibrateExport, WritesOnlyTheThresholdsInPlace) {
  const fs::path path = tmp / "export" / "config.json";
  const nlohmann::ordered_json before = nlohmann::ordered_json::parse(read_text_file(path));
  const ModelConfig c = read_config(path);
  const LabelTable labels = labels_for(c);
  const auto thresholds = calibrate_thresholds(labels);
  const auto previous = write_thresholds(tmp / "export", labels, thresholds);
  EXPECT_EQ(previous.at("action").easy, c.thresholds.at("action").easy);
  const ModelConfig after = read_config(path);
  EXPECT_DOUBLE_EQ(after.thresholds.at("action").easy, thresholds.at("action").easy);
  EXPECT_DOUBLE_EQ(after.thresholds.at("action").hard, thresholds.at("action").hard);
  nlohmann::ordered_json j = nlohmann::ordered_json::parse(read_text_file(path));
  std::vector<std::string> keys_before, keys_after;
  for (auto it = before.begin(); it != before.end(); ++it) keys_before.push_back(it.key());
  for (auto it = j.begin(); it != j.end(); ++it) keys_after.push_back(it.key());
  EXPECT_EQ(keys_after, keys_before);  // the same fields, in the same order
  j["thresholds"] = before["thresholds"];
  EXPECT_EQ(j, before);  // nothing else changed
  for (const auto& e : fs::directory_iterator(tmp / "export")) EXPECT_EQ(e.path().string().find(".tmp"), std::string::npos) << e.path();
}

TEST_F(CalibrateExport, RefusesWhatTheLabelsDoNotFit) {
  const ModelConfig c = read_config(tmp / "export" / "config.json");
  const LabelTable labels = labels_for(c);
  const auto thresholds = calibrate_thresholds(labels);
  const std::string teacher_config = read_text_file(tmp / "teacher" / "config.json");
  EXPECT_TRUE(throws_with([&] { write_thresholds(tmp / "teacher", labels, thresholds); }, {"config.json", "no scheduler section", "train-scheduler"}));
  EXPECT_EQ(read_text_file(tmp / "teacher" / "config.json"), teacher_config);
  ModelConfig fewer = c;
  fewer.budgets = {1, 2};
  EXPECT_TRUE(throws_with([&] { write_thresholds(tmp / "export", labels_for(fewer), calibrate_thresholds(labels_for(fewer))); }, {"budgets"}));
  EXPECT_TRUE(throws_with([&] { write_thresholds(tmp / "absent", labels, thresholds); }, {"absent", "no such export"}));
}

// The student export's own scheduler.safetensors with the __metadata__ scripts/train-scheduler gives its output.
fs::path trained_scheduler(const fs::path& student, const fs::path& out, const std::string& section,
                           const std::function<void(std::vector<std::pair<std::string, Tensor>>&)>& change = {}) {
  const SafetensorsFile f = SafetensorsFile::open(student / "scheduler.safetensors");
  std::vector<std::pair<std::string, Tensor>> tensors;
  for (const auto& e : f.entries()) tensors.emplace_back(e.name, f.tensor(e.name));
  if (change) change(tensors);
  std::map<std::string, std::string> metadata;
  if (!section.empty()) metadata["scheduler"] = section;
  write_safetensors(out, tensors, metadata);
  return out;
}

TEST_F(CalibrateExport, InstallsATrainedSchedulerIntoATeacherOnlyExport) {
  const ModelConfig student = read_config(tmp / "export" / "config.json");
  const LabelTable labels = labels_for(student);
  const auto thresholds = calibrate_thresholds(labels);
  const std::string section = R"({"width": 16, "layers": 4, "heads": 2, "ffn": 32, "modalities": ["action"]})";
  write_thresholds(tmp / "teacher", labels, thresholds, trained_scheduler(tmp / "export", tmp / "s.safetensors", section));
  const Export ex = load_export(tmp / "teacher");  // imports: the section, the file and the thresholds agree
  EXPECT_TRUE(ex.config.has_scheduler);
  EXPECT_FALSE(ex.config.has_interval);
  EXPECT_EQ(ex.config.scheduler.width, 16);
  EXPECT_DOUBLE_EQ(ex.config.thresholds.at("action").hard, thresholds.at("action").hard);
  EXPECT_EQ(read_text_file(tmp / "teacher" / "scheduler.safetensors"), read_text_file(tmp / "s.safetensors"));
}

TEST_F(CalibrateExport, RefusesASchedulerThatDoesNotFitItsSection) {
  const ModelConfig student = read_config(tmp / "export" / "config.json");
  const LabelTable labels = labels_for(student);
  const auto thresholds = calibrate_thresholds(labels);
  const std::string config = read_text_file(tmp / "teacher" / "config.json");
  const std::string section = R"({"width": 16, "layers": 4, "heads": 2, "ffn": 32, "modalities": ["action"]})";
  EXPECT_TRUE(throws_with([&] { write_thresholds(tmp / "teacher", labels, thresholds, trained_scheduler(tmp / "export", tmp / "a", "")); },
                          {"__metadata__ has no 'scheduler'", "train-scheduler"}));
  EXPECT_TRUE(throws_with([&] { write_thresholds(tmp / "teacher", labels, thresholds, trained_scheduler(tmp / "export", tmp / "b", "{")); },
                          {"__metadata__ scheduler", "not JSON"}));
  const std::string wider = R"({"width": 32, "layers": 4, "heads": 2, "ffn": 32, "modalities": ["action"]})";
  EXPECT_TRUE(throws_with([&] { write_thresholds(tmp / "teacher", labels, thresholds, trained_scheduler(tmp / "export", tmp / "c", wider)); },
                          {"do not match the model", "misshapen"}));
  EXPECT_TRUE(throws_with([&] {
    write_thresholds(tmp / "teacher", labels, thresholds, trained_scheduler(tmp / "export", tmp / "d", section, [](auto& t) { t.pop_back(); }));
  }, {"missing"}));
  EXPECT_EQ(read_text_file(tmp / "teacher" / "config.json"), config);  // nothing written
  EXPECT_FALSE(fs::exists(tmp / "teacher" / "scheduler.safetensors"));
}

}  // namespace
}  // namespace wam
