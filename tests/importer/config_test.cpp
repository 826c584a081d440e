#include "importer/config.h"

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <fstream>
#include <functional>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "base/error.h"
#include "importer/prompt_template.h"
#include "importer/synth.h"
#include "tests/test_util.h"

namespace wam {
namespace {

using nlohmann::json;
using ::testing::AllOf;
using ::testing::HasSubstr;
using ::testing::StartsWith;

// Every field of two configs, one EXPECT each, so a mismatch names the field.
void expect_same(const ModelConfig& a, const ModelConfig& b) {
  EXPECT_EQ(a.family, b.family);
  auto expert = [](const ExpertConfig& x, const ExpertConfig& y, const char* which) {
    SCOPED_TRACE(which);
    EXPECT_EQ(x.hidden_dim, y.hidden_dim);
    EXPECT_EQ(x.ffn_dim, y.ffn_dim);
    EXPECT_EQ(x.num_heads, y.num_heads);
    EXPECT_EQ(x.head_dim, y.head_dim);
    EXPECT_EQ(x.num_layers, y.num_layers);
    EXPECT_EQ(x.text_dim, y.text_dim);
    EXPECT_EQ(x.freq_dim, y.freq_dim);
    EXPECT_EQ(x.eps, y.eps);
  };
  expert(a.video, b.video, "video");
  expert(a.action, b.action, "action");
  EXPECT_EQ(a.video.in_dim, b.video.in_dim);
  EXPECT_EQ(a.video.out_dim, b.video.out_dim);
  EXPECT_EQ(a.video.patch_size, b.video.patch_size);
  EXPECT_EQ(a.action.action_dim, b.action.action_dim);
  EXPECT_EQ(a.action.horizon, b.action.horizon);
  EXPECT_EQ(a.action.num_registers, b.action.num_registers);
  EXPECT_EQ(a.und.hidden_dim, b.und.hidden_dim);
  EXPECT_EQ(a.und.ffn_dim, b.und.ffn_dim);
  EXPECT_EQ(a.und.num_layers, b.und.num_layers);
  EXPECT_EQ(a.und.eps, b.und.eps);
  EXPECT_EQ(a.und.vlm_input_dim, b.und.vlm_input_dim);
  EXPECT_EQ(a.und.vlm_projector_type, b.und.vlm_projector_type);
  EXPECT_EQ(a.vlm_max_len, b.vlm_max_len);
  EXPECT_EQ(a.num_video_frames, b.num_video_frames);
  EXPECT_EQ(a.has_interval, b.has_interval);
  EXPECT_EQ(a.has_scheduler, b.has_scheduler);
  EXPECT_EQ(a.text_len, b.text_len);
  EXPECT_EQ(a.proprio_dim, b.proprio_dim);
  EXPECT_EQ(a.prompt_template, b.prompt_template);
  EXPECT_EQ(a.latent_h, b.latent_h);
  EXPECT_EQ(a.latent_w, b.latent_w);
  EXPECT_EQ(a.canvas, b.canvas);
  EXPECT_EQ(a.shift, b.shift);
  EXPECT_EQ(a.budgets, b.budgets);
  EXPECT_EQ(a.interval_gate, b.interval_gate);
  EXPECT_EQ(a.scheduler.width, b.scheduler.width);
  EXPECT_EQ(a.scheduler.layers, b.scheduler.layers);
  EXPECT_EQ(a.scheduler.heads, b.scheduler.heads);
  EXPECT_EQ(a.scheduler.ffn, b.scheduler.ffn);
  EXPECT_EQ(a.scheduler.modalities, b.scheduler.modalities);
  ASSERT_EQ(a.thresholds.size(), b.thresholds.size());
  for (const auto& [m, t] : a.thresholds) {
    SCOPED_TRACE("thresholds." + m);
    ASSERT_TRUE(b.thresholds.count(m));
    EXPECT_EQ(t.easy, b.thresholds.at(m).easy);
    EXPECT_EQ(t.hard, b.thresholds.at(m).hard);
  }
}

class ConfigTest : public ::testing::Test {
 protected:
  // The tiny preset as config.json, mutable field by field.
  json base_ = json::parse(config_to_json(preset_config("tiny")));

  ModelConfig parse(const json& j) { return parse_config(j.dump(2)); }

  std::string error_of_text(const std::string& text, const std::string& label = "config.json") {
    try {
      parse_config(text, label);
    } catch (const Error& e) {
      return e.what();
    } catch (const std::exception& e) {
      ADD_FAILURE() << "parse_config threw a non-wam::Error: " << e.what();
      return "";
    }
    ADD_FAILURE() << "parse_config accepted: " << text;
    return "";
  }
  // The error for base_ changed by `mutate`.
  std::string error_of(const std::function<void(json&)>& mutate) {
    json j = base_;
    mutate(j);
    return error_of_text(j.dump(2));
  }
};

// Each rejection must read "config.json: <field path>: <what was expected>, got <value>".
#define EXPECT_REJECTED(mutation, message) \
  EXPECT_THAT(error_of([&](json& j) { mutation; }), AllOf(StartsWith("config.json: "), HasSubstr(message)))

// --- accepted configs ------------------------------------------------------------------------------------

TEST_F(ConfigTest, TinyPresetRoundTrips) {
  const ModelConfig tiny = preset_config("tiny");
  const ModelConfig parsed = parse_config(config_to_json(tiny));
  expect_same(parsed, tiny);
  EXPECT_EQ(json::parse(config_to_json(parsed)), base_);
}

TEST_F(ConfigTest, EveryPresetRoundTrips) {
  for (const std::string& preset : synth_presets()) {
    SCOPED_TRACE(preset);
    const ModelConfig c = preset_config(preset);
    expect_same(parse_config(config_to_json(c)), c);
  }
}

TEST_F(ConfigTest, EveryFieldLandsInItsOwnMember) {
  // Distinct values everywhere, so a field read into the wrong member shows.
  json& v = base_["video"];
  v["hidden_dim"] = 40, v["ffn_dim"] = 88, v["num_heads"] = 3, v["head_dim"] = 10, v["num_layers"] = 5;
  v["text_dim"] = 24, v["freq_dim"] = 18, v["eps"] = 1e-5, v["in_dim"] = 7, v["out_dim"] = 9;
  v["patch_size"] = {1, 3, 1};
  json& a = base_["action"];
  a["hidden_dim"] = 28, a["ffn_dim"] = 56, a["num_heads"] = 3, a["head_dim"] = 10, a["num_layers"] = 5;
  a["text_dim"] = 24, a["freq_dim"] = 22, a["eps"] = 3e-6, a["action_dim"] = 11, a["horizon"] = 13;
  base_["context"] = {{"text_len", 17}, {"proprio_dim", 19}};
  base_["observation"] = {{"latent_h", 6}, {"latent_w", 5}};
  base_["schedule"]["shift"] = 2.5;
  base_["budgets"] = {2, 4, 8, 64};
  base_["interval"]["gate"] = 0.25;
  base_["scheduler"] = {{"width", 24}, {"layers", 3}, {"heads", 6}, {"ffn", 40}, {"modalities", {"action", "state"}}};
  base_["thresholds"] = {{"action", {{"easy", 0.1}, {"hard", 0.9}}}, {"state", {{"easy", 0.0}, {"hard", 1.0}}}};

  const ModelConfig c = parse(base_);
  EXPECT_EQ(c.family, "fastwam");
  EXPECT_EQ(c.video.hidden_dim, 40);
  EXPECT_EQ(c.video.ffn_dim, 88);
  EXPECT_EQ(c.video.num_heads, 3);
  EXPECT_EQ(c.video.head_dim, 10);
  EXPECT_EQ(c.video.num_layers, 5);
  EXPECT_EQ(c.video.text_dim, 24);
  EXPECT_EQ(c.video.freq_dim, 18);
  EXPECT_EQ(c.video.eps, 1e-5);
  EXPECT_EQ(c.video.in_dim, 7);
  EXPECT_EQ(c.video.out_dim, 9);
  EXPECT_EQ(c.video.patch_size, (std::array<int64_t, 3>{1, 3, 1}));
  EXPECT_EQ(c.action.hidden_dim, 28);
  EXPECT_EQ(c.action.ffn_dim, 56);
  EXPECT_EQ(c.action.num_heads, 3);
  EXPECT_EQ(c.action.head_dim, 10);
  EXPECT_EQ(c.action.num_layers, 5);
  EXPECT_EQ(c.action.text_dim, 24);
  EXPECT_EQ(c.action.freq_dim, 22);
  EXPECT_EQ(c.action.eps, 3e-6);
  EXPECT_EQ(c.action.action_dim, 11);
  EXPECT_EQ(c.action.horizon, 13);
  EXPECT_EQ(c.text_len, 17);
  EXPECT_EQ(c.proprio_dim, 19);
  EXPECT_EQ(c.latent_h, 6);
  EXPECT_EQ(c.latent_w, 5);
  EXPECT_EQ(c.shift, 2.5);
  EXPECT_EQ(c.budgets, (std::vector<int>{2, 4, 8, 64}));
  EXPECT_EQ(c.interval_gate, 0.25);
  EXPECT_EQ(c.scheduler.width, 24);
  EXPECT_EQ(c.scheduler.layers, 3);
  EXPECT_EQ(c.scheduler.heads, 6);
  EXPECT_EQ(c.scheduler.ffn, 40);
  EXPECT_EQ(c.scheduler.modalities, (std::vector<std::string>{"action", "state"}));
  ASSERT_EQ(c.thresholds.size(), 2u);
  EXPECT_EQ(c.thresholds.at("action").easy, 0.1);
  EXPECT_EQ(c.thresholds.at("action").hard, 0.9);
  EXPECT_EQ(c.thresholds.at("state").easy, 0.0);
  EXPECT_EQ(c.thresholds.at("state").hard, 1.0);

  // And back: config_to_json writes the same document, which parses to the same config.
  EXPECT_EQ(json::parse(config_to_json(c)), base_);
  expect_same(parse_config(config_to_json(c)), c);
}

TEST_F(ConfigTest, BudgetsDefaultToOneThroughTen) {
  base_.erase("budgets");
  EXPECT_EQ(parse(base_).budgets, (std::vector<int>{1, 2, 3, 4, 5, 6, 7, 8, 9, 10}));
}

TEST_F(ConfigTest, AcceptsBoundaryValuesAndSynthRecord) {
  base_["budgets"] = {1, 64};
  base_["interval"]["gate"] = 0.0;
  base_["thresholds"]["action"] = {{"easy", 0.0}, {"hard", 1.0}};
  base_["video"]["eps"] = 1.0;
  base_["synth"] = {{"preset", "tiny"}, {"seed", 3}};  // written by wam synth, informational
  const ModelConfig c = parse(base_);
  EXPECT_EQ(c.budgets, (std::vector<int>{1, 64}));
  EXPECT_EQ(c.interval_gate, 0.0);
  EXPECT_EQ(c.thresholds.at("action").hard, 1.0);
  base_["interval"]["gate"] = 1;  // an integer is a number
  EXPECT_EQ(parse(base_).interval_gate, 1.0);
}

TEST_F(ConfigTest, ReadConfigNamesThePath) {
  testing::TempDir dir;
  const auto path = dir / "config.json";
  std::ofstream(path) << base_.dump();
  expect_same(read_config(path), preset_config("tiny"));
  std::ofstream(path) << R"({"format": 3})";
  try {
    read_config(path);
    ADD_FAILURE() << "read_config accepted a bad file";
  } catch (const Error& e) {
    EXPECT_THAT(std::string(e.what()), StartsWith(path.string() + ": format: expected a string, got 3"));
  }
  try {
    read_config(dir / "absent.json");
    ADD_FAILURE() << "read_config opened a missing file";
  } catch (const Error& e) {
    EXPECT_THAT(std::string(e.what()), StartsWith((dir / "absent.json").string() + ": cannot open"));
  }
}

// --- rejections ------------------------------------------------------------------------------------------

TEST_F(ConfigTest, RejectsNonPositiveIntegers) {
  EXPECT_REJECTED(j["action"]["num_heads"] = -3, "config.json: action.num_heads: expected a positive integer, got -3");
  EXPECT_REJECTED(j["video"]["hidden_dim"] = 0, "video.hidden_dim: expected a positive integer, got 0");
  EXPECT_REJECTED(j["video"]["ffn_dim"] = -1, "video.ffn_dim: expected a positive integer, got -1");
  EXPECT_REJECTED(j["action"]["horizon"] = 0, "action.horizon: expected a positive integer, got 0");
  EXPECT_REJECTED(j["action"]["action_dim"] = -14, "action.action_dim: expected a positive integer, got -14");
  EXPECT_REJECTED(j["video"]["in_dim"] = 0, "video.in_dim: expected a positive integer, got 0");
  EXPECT_REJECTED(j["video"]["out_dim"] = 0, "video.out_dim: expected a positive integer, got 0");
  EXPECT_REJECTED(j["context"]["text_len"] = 0, "context.text_len: expected a positive integer, got 0");
  EXPECT_REJECTED(j["context"]["proprio_dim"] = -2, "context.proprio_dim: expected a positive integer, got -2");
  EXPECT_REJECTED(j["observation"]["latent_h"] = 0, "observation.latent_h: expected a positive integer, got 0");
  EXPECT_REJECTED(j["scheduler"]["layers"] = 0, "scheduler.layers: expected a positive integer, got 0");
  EXPECT_REJECTED(j["scheduler"]["ffn"] = -32, "scheduler.ffn: expected a positive integer, got -32");
  EXPECT_REJECTED(j["scheduler"]["heads"] = 0, "scheduler.heads: expected a positive integer, got 0");
  // Beyond int64: must not wrap around into a "valid" number.
  EXPECT_REJECTED(j["video"]["num_layers"] = uint64_t(1) << 63, "video.num_layers: expected a positive integer, got 9223372036854775808");
}

TEST_F(ConfigTest, RejectsWrongTypesForIntegers) {
  EXPECT_REJECTED(j["video"]["hidden_dim"] = "48", R"(video.hidden_dim: expected a positive integer, got "48")");
  EXPECT_REJECTED(j["video"]["ffn_dim"] = 96.5, "video.ffn_dim: expected a positive integer, got 96.5");
  EXPECT_REJECTED(j["video"]["ffn_dim"] = 96.0, "video.ffn_dim: expected a positive integer, got 96.0");
  EXPECT_REJECTED(j["action"]["horizon"] = true, "action.horizon: expected a positive integer, got true");
  EXPECT_REJECTED(j["action"]["ffn_dim"] = nullptr, "action.ffn_dim: expected a positive integer, got null");
  EXPECT_REJECTED(j["context"]["text_len"] = json::array({8}), "context.text_len: expected a positive integer, got [8]");
}

TEST_F(ConfigTest, RejectsOddHeadAndFreqDims) {
  EXPECT_REJECTED((j["video"]["head_dim"] = 11, j["action"]["head_dim"] = 11),
                  "video.head_dim: expected a positive even integer, got 11");
  EXPECT_REJECTED(j["action"]["head_dim"] = 13, "action.head_dim: expected a positive even integer, got 13");
  EXPECT_REJECTED(j["video"]["freq_dim"] = 15, "video.freq_dim: expected a positive even integer, got 15");
  EXPECT_REJECTED(j["action"]["freq_dim"] = 17, "action.freq_dim: expected a positive even integer, got 17");
  EXPECT_REJECTED((j["video"]["head_dim"] = 4, j["action"]["head_dim"] = 4), "video.head_dim: 3D RoPE needs at least 6, got 4");
}

TEST_F(ConfigTest, RejectsNonPositiveEps) {
  EXPECT_REJECTED(j["video"]["eps"] = 0, "video.eps: expected a number in (0, 1], got 0");
  EXPECT_REJECTED(j["action"]["eps"] = -1e-6, "action.eps: expected a number in (0, 1], got -1e-06");
  EXPECT_REJECTED(j["action"]["eps"] = 2.0, "action.eps: expected a number in (0, 1], got 2.0");
  EXPECT_REJECTED(j["video"]["eps"] = "1e-6", R"(video.eps: expected a number, got "1e-6")");
  EXPECT_REJECTED(j["video"]["eps"] = false, "video.eps: expected a number, got false");
}

TEST_F(ConfigTest, RejectsBadPatchSize) {
  EXPECT_REJECTED(j["video"]["patch_size"] = json::array({1, 2}), "video.patch_size: expected 3 positive integers, got [1,2]");
  EXPECT_REJECTED(j["video"]["patch_size"] = json::array({1, 2, 2, 1}),
                  "video.patch_size: expected 3 positive integers, got [1,2,2,1]");
  EXPECT_REJECTED(j["video"]["patch_size"] = json::array({1, 2.0, 2}),
                  "video.patch_size: expected 3 positive integers, got [1,2.0,2]");
  EXPECT_REJECTED(j["video"]["patch_size"] = json::array({1, "2", 2}),
                  R"(video.patch_size: expected 3 positive integers, got [1,"2",2])");
  EXPECT_REJECTED(j["video"]["patch_size"] = json::array({1, 0, 2}), "video.patch_size: expected 3 positive integers, got [1,0,2]");
  EXPECT_REJECTED(j["video"]["patch_size"] = 2, "video.patch_size: expected 3 positive integers, got 2");
  EXPECT_REJECTED(j["video"]["patch_size"] = json::array({2, 2, 2}),
                  "video.patch_size: the first-frame prefix needs a temporal patch of 1, got 2");
}

TEST_F(ConfigTest, RejectsExpertMismatch) {
  EXPECT_REJECTED(j["action"]["num_heads"] = 3,
                  "action.num_heads: must equal video.num_heads (2) for joint attention, got 3");
  EXPECT_REJECTED(j["action"]["head_dim"] = 14, "action.head_dim: must equal video.head_dim (12) for joint attention, got 14");
  EXPECT_REJECTED(j["action"]["num_layers"] = 3,
                  "action.num_layers: must equal video.num_layers (2) for joint attention, got 3");
  EXPECT_REJECTED(j["video"]["text_dim"] = 64, "action.text_dim: must equal video.text_dim (64) for joint attention, got 32");
}

TEST_F(ConfigTest, RejectsLatentNotDivisibleByPatch) {
  EXPECT_REJECTED(j["observation"]["latent_h"] = 5, "observation.latent_h: 5 is not divisible by the patch height 2");
  EXPECT_REJECTED(j["observation"]["latent_w"] = 7, "observation.latent_w: 7 is not divisible by the patch width 2");
  EXPECT_REJECTED(j["video"]["patch_size"] = json::array({1, 1, 4}),
                  "observation.latent_w: 6 is not divisible by the patch width 4");
}

TEST_F(ConfigTest, RejectsBadShift) {
  EXPECT_REJECTED(j["schedule"]["shift"] = 0, "schedule.shift: expected a number in (0, 1000], got 0");
  EXPECT_REJECTED(j["schedule"]["shift"] = -5, "schedule.shift: expected a number in (0, 1000], got -5");
  EXPECT_REJECTED(j["schedule"]["shift"] = "5", R"(schedule.shift: expected a number, got "5")");
}

TEST_F(ConfigTest, RejectsBadBudgets) {
  EXPECT_REJECTED(j["budgets"] = json::array({3, 1, 2}), "budgets: expected distinct budgets in ascending order, got [3,1,2]");
  EXPECT_REJECTED(j["budgets"] = json::array({1, 2, 2}), "budgets: expected distinct budgets in ascending order, got [1,2,2]");
  EXPECT_REJECTED(j["budgets"] = json::array({0, 1}), "budgets: expected integers in 1..64, got 0");
  EXPECT_REJECTED(j["budgets"] = json::array({1, 65}), "budgets: expected integers in 1..64, got 65");
  EXPECT_REJECTED(j["budgets"] = json::array({-1}), "budgets: expected integers in 1..64, got -1");
  EXPECT_REJECTED(j["budgets"] = json::array(), "budgets: expected a non-empty array of integers in 1..64, got []");
  EXPECT_REJECTED(j["budgets"] = json::array({1, 2.5}), "budgets: expected integers in 1..64, got 2.5");
  EXPECT_REJECTED(j["budgets"] = json::array({1, "2"}), R"(budgets: expected integers in 1..64, got "2")");
  EXPECT_REJECTED(j["budgets"] = json::array({true}), "budgets: expected integers in 1..64, got true");
  EXPECT_REJECTED(j["budgets"] = 10, "budgets: expected a non-empty array of integers in 1..64, got 10");
  EXPECT_REJECTED(j["budgets"] = json::array({1, uint64_t(1) << 32 | 1}), "budgets: expected integers in 1..64, got 4294967297");
}

TEST_F(ConfigTest, RejectsGateOutsideUnitInterval) {
  EXPECT_REJECTED(j["interval"]["gate"] = -0.1, "interval.gate: expected a number in [0, 1], got -0.1");
  EXPECT_REJECTED(j["interval"]["gate"] = 1.5, "interval.gate: expected a number in [0, 1], got 1.5");
  EXPECT_REJECTED(j["interval"]["gate"] = "0.5", R"(interval.gate: expected a number, got "0.5")");
}

TEST_F(ConfigTest, RejectsSchedulerWidthNotDivisibleByHeads) {
  EXPECT_REJECTED(j["scheduler"]["heads"] = 3, "scheduler.heads: 3 does not divide scheduler.width 16");
  EXPECT_REJECTED((j["scheduler"]["width"] = 18, j["scheduler"]["heads"] = 4),
                  "scheduler.heads: 4 does not divide scheduler.width 18");
}

TEST_F(ConfigTest, RejectsBadModalities) {
  EXPECT_REJECTED(j["scheduler"]["modalities"] = json::array({"action", "action"}),
                  R"(scheduler.modalities: "action" listed twice)");
  EXPECT_REJECTED(j["scheduler"]["modalities"] = json::array(),
                  "scheduler.modalities: expected a non-empty array of strings, got []");
  EXPECT_REJECTED(j["scheduler"]["modalities"] = "action",
                  R"(scheduler.modalities: expected a non-empty array of strings, got "action")");
  EXPECT_REJECTED(j["scheduler"]["modalities"] = json::array({1}), "scheduler.modalities: expected strings, got 1");
}

TEST_F(ConfigTest, RejectsThresholdsForUnknownModality) {
  EXPECT_REJECTED(j["thresholds"]["video"] = json({{"easy", 0.5}, {"hard", 0.7}}),
                  "thresholds.video: not a modality in scheduler.modalities");
}

TEST_F(ConfigTest, RejectsMissingThresholdModality) {
  EXPECT_REJECTED(j["scheduler"]["modalities"] = json::array({"action", "state"}), "thresholds.state: missing");
  EXPECT_REJECTED(j["thresholds"].erase("action"), "thresholds.action: missing");
  EXPECT_REJECTED(j["thresholds"]["action"].erase("hard"), "thresholds.action.hard: missing");
  EXPECT_REJECTED(j["thresholds"]["action"] = 0.5, "thresholds.action: expected an object, got 0.5");
}

TEST_F(ConfigTest, RejectsThresholdsOutOfRange) {
  EXPECT_REJECTED(j["thresholds"]["action"]["easy"] = 1.5, "thresholds.action.easy: expected a number in [0, 1], got 1.5");
  EXPECT_REJECTED(j["thresholds"]["action"]["hard"] = -0.25,
                  "thresholds.action.hard: expected a number in [0, 1], got -0.25");
  EXPECT_REJECTED(j["thresholds"]["action"]["hard"] = "high", R"(thresholds.action.hard: expected a number, got "high")");
}

TEST_F(ConfigTest, RejectsUnknownFields) {
  EXPECT_REJECTED(j["shfit"] = 5, "config.json: shfit: unknown field (expected one of: format, format_version, family");
  EXPECT_REJECTED(j["schedule"]["shfit"] = 5, "schedule.shfit: unknown field (expected one of: shift)");
  EXPECT_REJECTED(j["video"]["hiden_dim"] = 48, "video.hiden_dim: unknown field (expected one of: hidden_dim, ffn_dim");
  EXPECT_REJECTED(j["action"]["patch_size"] = json::array({1, 2, 2}), "action.patch_size: unknown field");
  EXPECT_REJECTED(j["context"]["text_length"] = 8, "context.text_length: unknown field");
  EXPECT_REJECTED(j["observation"]["latent_d"] = 8, "observation.latent_d: unknown field");
  EXPECT_REJECTED(j["interval"]["gates"] = 0.5, "interval.gates: unknown field (expected one of: gate)");
  EXPECT_REJECTED(j["scheduler"]["depth"] = 4, "scheduler.depth: unknown field");
  EXPECT_REJECTED(j["thresholds"]["action"]["esay"] = 0.5, "thresholds.action.esay: unknown field (expected one of: easy, hard)");
}

TEST_F(ConfigTest, RejectsMissingFields) {
  EXPECT_REJECTED(j["video"].erase("hidden_dim"), "video.hidden_dim: missing");
  EXPECT_REJECTED(j["action"].erase("horizon"), "action.horizon: missing");
  EXPECT_REJECTED(j["video"].erase("patch_size"), "video.patch_size: missing");
  EXPECT_REJECTED(j["schedule"].erase("shift"), "schedule.shift: missing");
  EXPECT_REJECTED(j["scheduler"].erase("modalities"), "scheduler.modalities: missing");
  EXPECT_REJECTED(j.erase("thresholds"), "thresholds: missing");  // a scheduler needs its thresholds
  EXPECT_REJECTED(j.erase("format"), "format: missing");
  EXPECT_REJECTED(j.erase("family"), "family: missing");
  EXPECT_REJECTED(j.erase("observation"), "observation: missing");
}

// The interval branch and the scheduler are optional (a teacher-only export has neither); thresholds come with
// the scheduler; `source` is a flat provenance object kept as written.
TEST_F(ConfigTest, IntervalSchedulerAndThresholdsAreOptionalTogether) {
  json j = base_;
  j.erase("interval");
  ModelConfig c = parse(j);
  EXPECT_FALSE(c.has_interval);
  EXPECT_TRUE(c.has_scheduler);
  EXPECT_FALSE(c.teacher_only());
  j.erase("scheduler");
  j.erase("thresholds");
  c = parse(j);
  EXPECT_FALSE(c.has_scheduler);
  EXPECT_TRUE(c.teacher_only());
  EXPECT_TRUE(c.scheduler.modalities.empty());
  const json again = json::parse(config_to_json(c));
  for (const char* key : {"interval", "scheduler", "thresholds", "source"}) EXPECT_FALSE(again.contains(key)) << key;
  EXPECT_REJECTED(j.erase("scheduler"), "thresholds: given without a scheduler section");
}

TEST_F(ConfigTest, SourceIsAFlatObjectKeptAsWritten) {
  json j = base_;
  j["source"] = {{"checkpoint", "robotwin_uncond_3cam_384.pt"}, {"step", 20000}, {"sha256", nullptr}, {"keys", {"a", "b"}}};
  const ModelConfig c = parse(j);
  EXPECT_EQ(json::parse(c.source), j["source"]);
  EXPECT_EQ(json::parse(config_to_json(c))["source"], j["source"]);
  EXPECT_REJECTED(j["source"] = "file.pt", "source: expected an object, got \"file.pt\"");
  EXPECT_REJECTED(j["source"] = json::parse(R"({"nested": {"a": 1}})"), "source.nested: expected a string, number, boolean, null or an array");
  EXPECT_REJECTED(j["source"] = json::parse(R"({"list": [{"a": 1}]})"), "source.list: expected a string");
}

TEST_F(ConfigTest, RejectsNestedNonObjects) {
  EXPECT_REJECTED(j["video"] = json::array(), "video: expected an object, got []");
  EXPECT_REJECTED(j["schedule"] = 5, "schedule: expected an object, got 5");
}

TEST_F(ConfigTest, RejectsWrongFormatVersionOrFamily) {
  EXPECT_REJECTED(j["format"] = "anystep-wam", R"(config.json: format: expected "anystep-wam-export", got "anystep-wam")");
  EXPECT_REJECTED(j["format"] = 1, "format: expected a string, got 1");
  EXPECT_REJECTED(j["format_version"] = 2, "format_version: this engine reads version 1, got 2");
  EXPECT_REJECTED(j["format_version"] = 0, "format_version: expected a positive integer, got 0");
  EXPECT_REJECTED(j["format_version"] = "1", R"(format_version: expected a positive integer, got "1")");
  EXPECT_REJECTED(j["family"] = "wan", R"(family: expected "fastwam" or "motus", got "wan")");
}

TEST_F(ConfigTest, RejectsInvalidJson) {
  EXPECT_THAT(error_of_text("{\"format\": "), StartsWith("config.json: not valid JSON ("));
  EXPECT_THAT(error_of_text("", "my/config.json"), StartsWith("my/config.json: not valid JSON ("));
  // A number JSON can hold but a double cannot: nlohmann reports it as out_of_range, not parse_error.
  EXPECT_THAT(error_of_text(R"({"format": 1e999})"), StartsWith("config.json: not valid JSON ("));
}

TEST_F(ConfigTest, RejectsJsonThatIsNotAnObject) {
  EXPECT_EQ(error_of_text("[]"), "config.json: expected an object, got []");
  EXPECT_EQ(error_of_text("42"), "config.json: expected an object, got 42");
  EXPECT_EQ(error_of_text("null"), "config.json: expected an object, got null");
}

// --- observation.canvas ----------------------------------------------------------------------------------

// The tiny preset's canvas (robotwin layout at its 4 x 6 latent): 64 x 96, head 48 x 96 over wrists 16 x 48.
// context.prompt_template (importer/prompt_template.h): optional, kept as written, checked at import.
TEST_F(ConfigTest, PromptTemplateIsOptionalAndKeptAsWritten) {
  EXPECT_EQ(parse(base_).prompt_template, kFastWamPromptTemplate);  // wam synth writes upstream's
  base_["context"]["prompt_template"] = "{{literal}} then {task}, and {task} again";
  const ModelConfig c = parse(base_);
  EXPECT_EQ(c.prompt_template, "{{literal}} then {task}, and {task} again");
  EXPECT_EQ(json::parse(config_to_json(c)), base_);
  base_["context"].erase("prompt_template");
  const ModelConfig none = parse(base_);
  EXPECT_EQ(none.prompt_template, "");
  EXPECT_FALSE(json::parse(config_to_json(none))["context"].contains("prompt_template"));
}

TEST_F(ConfigTest, RejectsBadPromptTemplates) {
  EXPECT_REJECTED(j["context"]["prompt_template"] = 3, "context.prompt_template: expected a string, got 3");
  EXPECT_REJECTED(j["context"]["prompt_template"] = "no field", "context.prompt_template: no {task} field");
  EXPECT_REJECTED(j["context"]["prompt_template"] = "", "context.prompt_template: no {task} field");
  EXPECT_REJECTED(j["context"]["prompt_template"] = "{task} in {place}",
                  "context.prompt_template: field {place} at offset 10 is not {task}");
  EXPECT_REJECTED(j["context"]["prompt_template"] = "{task!r}", "context.prompt_template: field {task!r} at offset 0");
  EXPECT_REJECTED(j["context"]["prompt_template"] = "{} {task}", "context.prompt_template: field {} at offset 0");
  EXPECT_REJECTED(j["context"]["prompt_template"] = "{task} }", "context.prompt_template: a single '}' at offset 7");
  EXPECT_REJECTED(j["context"]["prompt_template"] = "{task} {", "context.prompt_template: the '{' at offset 7 has no closing '}'");
}

TEST_F(ConfigTest, CanvasParsesIntoItsMembers) {
  const json& canvas = base_["observation"]["canvas"];
  EXPECT_EQ(canvas, json::parse(R"({"height": 64, "width": 96, "resample": "pil-bilinear", "cameras": [
      {"name": "head", "fit": "stretch", "size": [48, 96], "at": [0, 0], "rotate180": false},
      {"name": "left", "fit": "stretch", "size": [16, 48], "at": [48, 0], "rotate180": false},
      {"name": "right", "fit": "stretch", "size": [16, 48], "at": [48, 48], "rotate180": false}]})"));
  json j = base_;
  j["observation"]["canvas"]["cameras"][2] = {{"name", "wrist_2"}, {"fit", "cover"}, {"size", {16, 48}}, {"at", {48, 48}},
                                              {"rotate180", true}};
  const ModelConfig c = parse(j);
  ASSERT_TRUE(c.canvas);
  EXPECT_EQ(c.canvas->height, 64);
  EXPECT_EQ(c.canvas->width, 96);
  EXPECT_EQ(c.canvas->resample, "pil-bilinear");
  ASSERT_EQ(c.canvas->cameras.size(), 3u);
  EXPECT_EQ(c.canvas->cameras[0], (CanvasCamera{"head", CanvasFit::kStretch, 48, 96, 0, 0, false}));
  EXPECT_EQ(c.canvas->cameras[1], (CanvasCamera{"left", CanvasFit::kStretch, 16, 48, 48, 0, false}));
  EXPECT_EQ(c.canvas->cameras[2], (CanvasCamera{"wrist_2", CanvasFit::kCover, 16, 48, 48, 48, true}));
  EXPECT_EQ(json::parse(config_to_json(c)), j);
}

TEST_F(ConfigTest, CanvasIsOptional) {
  base_["observation"].erase("canvas");
  const ModelConfig c = parse(base_);
  EXPECT_FALSE(c.canvas);
  EXPECT_FALSE(json::parse(config_to_json(c))["observation"].contains("canvas"));
}

// Upstream's deployment canvases (../shared/specs/pixels.md section 2) at the release's latents.
TEST_F(ConfigTest, TaskPresetsCarryTheDeploymentCanvases) {
  const ModelConfig robotwin = preset_config("base", "robotwin");
  ASSERT_TRUE(robotwin.canvas);
  EXPECT_EQ(*robotwin.canvas, (CanvasConfig{384, 320, "pil-bilinear",
                                            {{"head", CanvasFit::kStretch, 256, 320, 0, 0, false},
                                             {"left", CanvasFit::kStretch, 128, 160, 256, 0, false},
                                             {"right", CanvasFit::kStretch, 128, 160, 256, 160, false}}}));
  for (const std::string& preset : synth_presets()) {
    SCOPED_TRACE(preset);
    const ModelConfig libero = preset_config(preset, "libero");
    ASSERT_TRUE(libero.canvas);
    EXPECT_EQ(*libero.canvas, (CanvasConfig{224, 448, "pil-bilinear",
                                            {{"agentview", CanvasFit::kCover, 224, 224, 0, 0, true},
                                             {"wrist", CanvasFit::kCover, 224, 224, 0, 224, true}}}));
    expect_same(parse_config(config_to_json(preset_config(preset, "robotwin"))), preset_config(preset, "robotwin"));
  }
  EXPECT_EQ(preset_config("small", "robotwin").canvas->cameras[0].height, 80);  // 2/3 of 128, to 16 pixels
}

#define EXPECT_CANVAS_REJECTED(mutation, message) \
  EXPECT_REJECTED(json& c = j["observation"]["canvas"]; mutation, message)

// observation.encoder / latent_mean / latent_std: the latent's normalization, all three or none (wam synth
// writes them: upstream's Wan2.2 literals cycled to the preset's in_dim).
TEST_F(ConfigTest, ReadsTheLatentNormalizationAndRejectsBadOnes) {
  const ModelConfig c = parse(base_);
  EXPECT_EQ(c.encoder, "wan2.2-vae");
  ASSERT_EQ(c.latent_mean.size(), size_t(c.video.in_dim));
  EXPECT_FLOAT_EQ(c.latent_mean[0], -0.2289f);
  EXPECT_FLOAT_EQ(c.latent_std[1], 1.0364f);
  json none = base_;
  for (const char* key : {"encoder", "latent_mean", "latent_std"}) none["observation"].erase(key);
  EXPECT_TRUE(parse(none).encoder.empty());
  auto rejected = [&](const std::function<void(json&)>& mutate, const std::string& message) {
    const std::string e = error_of([&](json& j) { mutate(j["observation"]); });
    EXPECT_NE(e.find(message), std::string::npos) << e;
  };
  rejected([](json& o) { o.erase("latent_std"); }, "observation.latent_std: missing");
  rejected([](json& o) { o.erase("encoder"); }, "observation.encoder: missing");
  rejected([](json& o) { o["encoder"] = "sd-vae"; }, R"(observation.encoder: expected "wan2.2-vae")");
  rejected([](json& o) { o["latent_mean"] = json::array({1, 2}); }, "observation.latent_mean: expected an array of video.in_dim = 8 numbers");
  rejected([](json& o) { o["latent_std"][3] = 0; }, "observation.latent_std: [3] = 0: expected a finite number > 0");
  rejected([](json& o) { o["latent_mean"][2] = "x"; }, "observation.latent_mean: [2] = \"x\"");
}

TEST_F(ConfigTest, RejectsBadCanvasFields) {
  EXPECT_CANVAS_REJECTED(c["size"] = 5, "observation.canvas.size: unknown field (expected one of: height, width, resample, cameras)");
  EXPECT_CANVAS_REJECTED(c["cameras"][1]["sizes"] = json::array({16, 48}),
                         "observation.canvas.cameras[1].sizes: unknown field (expected one of: name, fit, size, at, rotate180)");
  EXPECT_CANVAS_REJECTED(c.erase("cameras"), "observation.canvas.cameras: missing");
  EXPECT_CANVAS_REJECTED(c["cameras"][0].erase("rotate180"), "observation.canvas.cameras[0].rotate180: missing");
  EXPECT_CANVAS_REJECTED(c = json::array(), "observation.canvas: expected an object, got []");
  EXPECT_CANVAS_REJECTED(c["height"] = 0, "observation.canvas.height: expected a positive integer, got 0");
  EXPECT_CANVAS_REJECTED(c["width"] = 16384, "observation.canvas.width: expected at most 8192, got 16384");
  EXPECT_CANVAS_REJECTED(c["resample"] = "cv-linear",
                         R"(observation.canvas.resample: expected "pil-bilinear" (Pillow's Image.BILINEAR, the only resampling built), got "cv-linear")");
  EXPECT_CANVAS_REJECTED(c["cameras"] = json::array(), "observation.canvas.cameras: expected an array of 1 to 16 cameras, got []");
  EXPECT_CANVAS_REJECTED(c["cameras"] = json::object(), "observation.canvas.cameras: expected an array of 1 to 16 cameras, got {}");
  EXPECT_CANVAS_REJECTED(c["cameras"][0]["fit"] = "contain",
                         R"(observation.canvas.cameras[0].fit: expected "stretch" or "cover", got "contain")");
  EXPECT_CANVAS_REJECTED(c["cameras"][0]["fit"] = "cover-crop", R"(expected "stretch" or "cover", got "cover-crop")");
  EXPECT_CANVAS_REJECTED(c["cameras"][2]["rotate180"] = 180,
                         "observation.canvas.cameras[2].rotate180: expected true or false, got 180");
  EXPECT_CANVAS_REJECTED(c["cameras"][1]["size"] = json::array({0, 48}),
                         "observation.canvas.cameras[1].size: expected 2 positive integers of at most 8192, got [0,48]");
  EXPECT_CANVAS_REJECTED(c["cameras"][1]["size"] = json::array({16}),
                         "observation.canvas.cameras[1].size: expected 2 positive integers, got [16]");
  EXPECT_CANVAS_REJECTED(c["cameras"][1]["at"] = json::array({48, -1}),
                         "observation.canvas.cameras[1].at: expected 2 non-negative integers of at most 8192, got [48,-1]");
  EXPECT_CANVAS_REJECTED(c["cameras"][1]["at"] = json::array({48, 0.5}),
                         "observation.canvas.cameras[1].at: expected 2 non-negative integers of at most 8192, got [48,0.5]");
}

TEST_F(ConfigTest, RejectsBadCameraNames) {
  EXPECT_CANVAS_REJECTED(c["cameras"][2]["name"] = "left",
                         R"(observation.canvas.cameras[2].name: "left" is already the name of an earlier camera)");
  EXPECT_CANVAS_REJECTED(c["cameras"][0]["name"] = "",
                         R"(observation.canvas.cameras[0].name: expected 1 to 64 letters, digits, '_' or '-', got "")");
  EXPECT_CANVAS_REJECTED(c["cameras"][0]["name"] = "head cam", R"(cameras[0].name: expected 1 to 64 letters, digits)");
  EXPECT_CANVAS_REJECTED(c["cameras"][0]["name"] = std::string(65, 'a'), "cameras[0].name: expected 1 to 64 letters");
  EXPECT_CANVAS_REJECTED(c["cameras"][0]["name"] = 3, "observation.canvas.cameras[0].name: expected a string, got 3");
}

// The canvas is the latent in pixels (16 per latent position, a whole number of 2 x 2 patches).
TEST_F(ConfigTest, RejectsACanvasThatIsNotTheLatent) {
  EXPECT_CANVAS_REJECTED(c["height"] = 48, "observation.canvas.height: expected a multiple of 32 (16 for the VAE x the patch's 2), got 48");
  EXPECT_CANVAS_REJECTED(c["width"] = 100, "observation.canvas.width: expected a multiple of 32 (16 for the VAE x the patch's 2), got 100");
  EXPECT_CANVAS_REJECTED(c["height"] = 96,
                         "observation.canvas.height: 96 pixels encode to 6 latent rows or columns, but observation.latent_h is 4 "
                         "(expected 64)");
  EXPECT_CANVAS_REJECTED(c["width"] = 64, "observation.canvas.width: 64 pixels encode to 4 latent rows or columns, but "
                                          "observation.latent_w is 6 (expected 96)");
}

TEST_F(ConfigTest, RejectsTilesThatDoNotCoverTheCanvasExactly) {
  EXPECT_CANVAS_REJECTED(c["cameras"][2]["at"] = json::array({48, 49}),
                         R"(observation.canvas.cameras[2].at: the 16 x 48 tile at [48, 49] reaches past the 64 x 96 canvas)");
  EXPECT_CANVAS_REJECTED(c["cameras"][1]["at"] = json::array({49, 0}),
                         "observation.canvas.cameras[1].at: the 16 x 48 tile at [49, 0] reaches past the 64 x 96 canvas");
  EXPECT_CANVAS_REJECTED(c["cameras"][2]["at"] = json::array({48, 40}),
                         "observation.canvas.cameras[2].at: the 16 x 48 tile at [48, 40] overlaps camera \"left\"'s 16 x 48 "
                         "tile at [48, 0]");
  EXPECT_CANVAS_REJECTED(c["cameras"][1]["at"] = json::array({40, 0}), R"(overlaps camera "head"'s 48 x 96 tile at [0, 0])");
  // Gaps: the first uncovered pixel in row-major order is named.
  EXPECT_CANVAS_REJECTED(c["cameras"].erase(2),
                         "observation.canvas.cameras: the tiles cover 5376 of the 64 x 96 canvas's pixels, not [48, 48] "
                         "(they must cover it exactly)");
  EXPECT_CANVAS_REJECTED((c["cameras"][1]["size"] = json::array({16, 40}), c["cameras"][1]["at"] = json::array({48, 8})),
                         "the tiles cover 6016 of the 64 x 96 canvas's pixels, not [48, 0]");
  EXPECT_CANVAS_REJECTED((c["cameras"][0]["size"] = json::array({40, 96}), c["cameras"][0]["at"] = json::array({8, 0})),
                         "not [0, 0] (they must cover it exactly)");
  EXPECT_CANVAS_REJECTED(c["cameras"][0]["size"] = json::array({47, 96}), "not [47, 0]");
  EXPECT_CANVAS_REJECTED(c["cameras"][0]["size"] = json::array({48, 95}), "not [0, 95]");
  json many = json::array();
  for (int i = 0; i < 17; ++i) many.push_back(base_["observation"]["canvas"]["cameras"][0]);
  EXPECT_CANVAS_REJECTED(c["cameras"] = many, "observation.canvas.cameras: expected an array of 1 to 16 cameras");
}

// --- the motus family ------------------------------------------------------------------------------------

class MotusConfigTest : public ConfigTest {
 protected:
  MotusConfigTest() { base_ = json::parse(config_to_json(motus_preset_config("tiny"))); }
};

TEST_F(MotusConfigTest, EveryPresetRoundTrips) {
  for (const std::string& preset : motus_synth_presets()) {
    SCOPED_TRACE(preset);
    const ModelConfig c = motus_preset_config(preset);
    const ModelConfig parsed = parse_config(config_to_json(c));
    expect_same(parsed, c);
    EXPECT_FALSE(parsed.has_interval);
    EXPECT_FALSE(parsed.has_scheduler);
    EXPECT_EQ(json::parse(config_to_json(parsed)), json::parse(config_to_json(c)));
  }
}

TEST_F(MotusConfigTest, FullIsUpstreamsRoboTwinModel) {
  const ModelConfig c = parse_config(config_to_json(motus_preset_config("full")));
  EXPECT_EQ(c.video.hidden_dim, 3072);
  EXPECT_EQ(c.action.hidden_dim, 1024);
  EXPECT_EQ(c.und.hidden_dim, 512);
  EXPECT_EQ(c.action.num_heads * c.action.head_dim, 3072);  // the action expert attends in the video's head space
  EXPECT_EQ(c.latent_frames() * c.video_tokens(), 360);
  EXPECT_EQ(c.action_tokens(), 21);
  EXPECT_EQ(c.text_len, 512);
}

TEST_F(MotusConfigTest, EveryFieldLandsInItsOwnMember) {
  base_["action"] = {{"hidden_dim", 28}, {"ffn_dim", 56}, {"num_layers", 2}, {"freq_dim", 256}, {"eps", 3e-6},
                     {"action_dim", 11}, {"horizon", 12}, {"num_registers", 5}};
  base_["und"] = {{"hidden_dim", 20}, {"ffn_dim", 44}, {"num_layers", 2}, {"eps", 2e-5}, {"vlm_input_dim", 30},
                  {"vlm_projector_type", "linear"}};
  base_["context"] = {{"text_len", 17}, {"proprio_dim", 19}, {"vlm_max_len", 9}};
  base_["observation"] = {{"latent_h", 8}, {"latent_w", 2}, {"num_video_frames", 12}};
  const ModelConfig c = parse(base_);
  EXPECT_EQ(c.family, "motus");
  EXPECT_EQ(c.action.hidden_dim, 28);
  EXPECT_EQ(c.action.ffn_dim, 56);
  EXPECT_EQ(c.action.eps, 3e-6);
  EXPECT_EQ(c.action.action_dim, 11);
  EXPECT_EQ(c.action.horizon, 12);
  EXPECT_EQ(c.action.num_registers, 5);
  EXPECT_EQ(c.action.num_heads, c.video.num_heads);
  EXPECT_EQ(c.action.head_dim, c.video.head_dim);
  EXPECT_EQ(c.und.hidden_dim, 20);
  EXPECT_EQ(c.und.ffn_dim, 44);
  EXPECT_EQ(c.und.eps, 2e-5);
  EXPECT_EQ(c.und.vlm_input_dim, 30);
  EXPECT_EQ(c.und.vlm_projector_type, "linear");
  EXPECT_EQ(c.text_len, 17);
  EXPECT_EQ(c.proprio_dim, 19);
  EXPECT_EQ(c.vlm_max_len, 9);
  EXPECT_EQ(c.latent_h, 8);
  EXPECT_EQ(c.latent_w, 2);
  EXPECT_EQ(c.num_video_frames, 12);
  EXPECT_EQ(c.latent_frames(), 4);
}

TEST_F(MotusConfigTest, RejectsWhatUpstreamCannotBe) {
  EXPECT_REJECTED(j["action"]["num_layers"] = 3,
                  "action.num_layers: must equal video.num_layers (2): the three experts share one attention per layer, got 3");
  EXPECT_REJECTED(j["und"]["num_layers"] = 1, "und.num_layers: must equal video.num_layers (2)");
  EXPECT_REJECTED(j["action"]["freq_dim"] = 16, "action.freq_dim: must be 256 (upstream's ActionExpert hard-codes it), got 16");
  EXPECT_REJECTED(j["video"]["hidden_dim"] = 48, "video.hidden_dim: Wan's width is num_heads x head_dim = 32, got 48");
  EXPECT_REJECTED(j["video"]["patch_size"] = json::array({1, 1, 2}), "video.patch_size: motus's token grid is [T, latent_h / 2, "
                                                                      "latent_w / 2] (upstream's grid_sizes), so it must be [1, 2, 2], got [1,1,2]");
  EXPECT_REJECTED(j["schedule"]["shift"] = 5.0, "schedule.shift: motus denoises on the linear schedule t_i = 1 - i/K (upstream's), so it must be 1, got 5");
  EXPECT_REJECTED(j["observation"]["num_video_frames"] = 6, "observation.num_video_frames: expected a multiple of 4");
  EXPECT_REJECTED(j["action"]["horizon"] = 12, "action.horizon: expected a multiple of observation.num_video_frames (8");
  EXPECT_REJECTED(j["observation"]["latent_w"] = 5, "observation.latent_w: expected a positive even integer, got 5");
  EXPECT_REJECTED(j["action"]["num_registers"] = 0, "action.num_registers: expected a positive integer, got 0");
  EXPECT_REJECTED(j["context"]["vlm_max_len"] = 0, "context.vlm_max_len: expected a positive integer, got 0");
  EXPECT_REJECTED(j["context"].erase("vlm_max_len"), "context.vlm_max_len: missing");
  EXPECT_REJECTED(j.erase("und"), "und: missing");
}

TEST_F(MotusConfigTest, RejectsBadProjectorTypes) {
  for (const char* type : {"mlp0x_silu", "mlpx_silu", "mlp3x_gelu", "mlp129x_silu", "mlp03x_silu", "Linear", ""})
    EXPECT_REJECTED(j["und"]["vlm_projector_type"] = type, "und.vlm_projector_type: expected \"linear\" or \"mlp<N>x_silu\" with N in 1..128");
  for (const char* type : {"linear", "mlp1x_silu", "mlp3x_silu", "mlp128x_silu"}) {
    base_["und"]["vlm_projector_type"] = type;
    EXPECT_EQ(parse(base_).und.vlm_projector_type, type);
  }
  EXPECT_EQ(projector_layers("linear"), 1);
  EXPECT_EQ(projector_layers("mlp3x_silu"), 3);
  EXPECT_EQ(projector_layers("mlp12x_silu"), 12);
  EXPECT_EQ(projector_layers("mlp3x_silu "), 0);
}

TEST_F(MotusConfigTest, FieldsOfTheOtherFamilyAreUnknown) {
  // The action expert has no heads or text of its own (it attends in the video's head space, no cross-attention).
  EXPECT_REJECTED(j["action"]["num_heads"] = 2, "action.num_heads: unknown field (expected one of: hidden_dim, ffn_dim, num_layers, "
                                                "freq_dim, eps, action_dim, horizon, num_registers)");
  EXPECT_REJECTED(j["action"]["text_dim"] = 24, "action.text_dim: unknown field");
  EXPECT_REJECTED(j["observation"]["canvas"] = json::object(), "observation.canvas: unknown field");
  EXPECT_REJECTED(j["context"]["prompt_template"] = "{task}", "context.prompt_template: unknown field");
  // The AnyStep parts are not built for motus yet: refused, not ignored.
  EXPECT_REJECTED(j["interval"] = json::object({{"gate", 0.5}}), "interval: not built for family motus yet (issue 22");
  EXPECT_REJECTED(j["scheduler"] = json::object(), "scheduler: not built for family motus yet");
  // A fastwam config has no und section.
  json fastwam = json::parse(config_to_json(preset_config("tiny")));
  fastwam["und"] = base_["und"];
  EXPECT_THAT(error_of_text(fastwam.dump()), HasSubstr("config.json: und: unknown field"));
}

}  // namespace
}  // namespace wam
