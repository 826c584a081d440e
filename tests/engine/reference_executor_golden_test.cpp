// The reference executor against PyTorch: tests/reference/make_goldens.py builds the same networks from the
// same export files with its own PyTorch modules (float64) and its outputs are committed as goldens. Here
// the C++ side synthesizes the same export (deterministic), runs the same inputs and must agree within
// |a - b| <= 1e-5 + 1e-4 |b|. A mismatch after a change to `wam synth` means: regenerate with scripts/make-goldens.
// Every test runs on every golden file of make_goldens.py (tiny, small: RoboTwin; tiny-libero: LIBERO's A = 7,
// P = 8 and 98 video tokens); each file's metadata names the export it was made from (preset, task, seed).
#include <gtest/gtest.h>

#include <nlohmann/json.hpp>

#include "engine/reference_executor.h"
#include "graph/passes/hoisting.h"
#include "importer/export.h"
#include "importer/safetensors.h"
#include "importer/synth.h"
#include <algorithm>
#include <cctype>
#include <filesystem>
#include <set>

#include "kernels/kernels.h"
#include "runtime/bundle.h"
#include "runtime/engine_runner.h"
#include "runtime/reference_runner.h"
#include "tests/runtime/run_util.h"
#include "tests/test_util.h"

namespace wam {
namespace {

using testing::all_close;
using testing::kAtol;
using testing::kRtol;

// The golden files make_goldens.py writes (format anystep-wam-goldens), by file stem, sorted. A file that cannot
// be read is listed too, so that its tests fail rather than vanish.
std::vector<std::string> golden_files() {
  std::vector<std::string> out;
  for (const auto& entry : std::filesystem::directory_iterator(WAM_GOLDEN_DIR)) {
    if (entry.path().extension() != ".safetensors") continue;
    try {
      const SafetensorsFile file = SafetensorsFile::open(entry.path());
      const auto it = file.metadata().find("format");
      if (it == file.metadata().end() || it->second != "anystep-wam-goldens") continue;
    } catch (const std::exception&) {
    }
    out.push_back(entry.path().stem().string());
  }
  std::sort(out.begin(), out.end());
  return out;
}

// scripts/make-goldens writes these; a golden that goes missing fails here instead of silently running no test.
TEST(GoldenFiles, EveryPresetAndTaskHasItsGolden) {
  EXPECT_EQ(golden_files(), (std::vector<std::string>{"small", "tiny", "tiny-libero"}));
}

class GoldenTest : public ::testing::TestWithParam<std::string> {
 protected:
  static void SetUpTestSuite() {}

  void SetUp() override {
    golden_ = std::make_unique<SafetensorsFile>(SafetensorsFile::open(std::string(WAM_GOLDEN_DIR) + "/" + GetParam() + ".safetensors"));
    const auto& meta = golden_->metadata();
    SynthOptions options;
    options.preset = meta.at("export");
    // The RoboTwin goldens predate tasks and have no export_task (check_goldens.py reads it the same way).
    options.task = meta.count("export_task") ? meta.at("export_task") : "robotwin";
    options.seed = std::stoull(meta.at("export_seed"));
    synthesize_export(dir_ / "export", options);
    model_ = std::make_unique<Export>(load_export(dir_ / "export"));
    TensorMap given = {{"noise", g("input.noise")}, {"text", g("input.text")}, {"text_mask", g("input.text_mask")},
                       {"state", g("input.state")}, {"obs_latent", g("input.obs_latent")}};
    TensorMap generated;
    inputs_ = complete_inputs(model_->config, given, 0, generated);
    ASSERT_TRUE(generated.empty());
  }

  Tensor g(const std::string& name) const { return golden_->tensor(name); }
  std::vector<std::vector<double>> cases(const std::string& key) const {
    return nlohmann::json::parse(golden_->metadata().at(key)).get<std::vector<std::vector<double>>>();
  }

  testing::TempDir dir_;
  std::unique_ptr<SafetensorsFile> golden_;
  std::unique_ptr<Export> model_;
  CallInputs inputs_;
};

// The prologue's video K/V, and the action expert's cross-attention K/V, which the step computes from the
// embedded context and the compiler hoists into the prologue: checked after hoisting, against PyTorch.
TEST_P(GoldenTest, PrologueMatchesPyTorch) {
  ModelGraphs graphs = model_->student_graphs();
  TensorMap weights = model_->weights;
  PassContext ctx;
  ctx.weights = &weights;
  ctx.evaluate = [](const Graph& g, const TensorMap& w, const TensorMap& in) { return run_reference(g, w, in); };
  const Graph step = graphs.step;
  run_hoisting(graphs.prologue, graphs.step, ctx);
  const ReferenceRunner runner(*model_);
  const TensorMap unhoisted = runner.prologue(inputs_);
  const TensorMap out = run_reference(graphs.prologue, weights,
                                      {{"text", inputs_.text}, {"context_mask", unhoisted.at("context_mask")},
                                       {"state", g("input.state_normalized")}, {"obs_latent", inputs_.obs_latent}});
  const std::vector<int> layers = nlohmann::json::parse(golden_->metadata().at("prologue_layers")).get<std::vector<int>>();
  ASSERT_FALSE(layers.empty());
  for (int n : layers) {
    const std::string id = std::to_string(n);
    for (const std::string& name : {"video." + id + ".k", "video." + id + ".v"}) {
      EXPECT_TRUE(all_close(out.at(name), g("prologue." + name), kAtol, kRtol)) << name;
      EXPECT_TRUE(all_close(unhoisted.at(name), g("prologue." + name), kAtol, kRtol)) << name;
    }
    // The values the layer's cross-attention reads as keys and values.
    const ValueId attention = step.find("mixtures.action.blocks." + id + ".cross_attn:attention");
    ASSERT_GE(attention, 0);
    const Node& node = step.nodes()[step.value(attention).producer];
    EXPECT_TRUE(all_close(out.at(step.value(node.inputs[1]).name), g("prologue.action." + id + ".cross_k"), kAtol, kRtol)) << n;
    EXPECT_TRUE(all_close(out.at(step.value(node.inputs[2]).name), g("prologue.action." + id + ".cross_v"), kAtol, kRtol)) << n;
  }
  EXPECT_TRUE(all_close(unhoisted.at("video_head"), g("prologue.video_head"), kAtol, kRtol));
  const Tensor& mask = unhoisted.at("context_mask");
  const Tensor golden_mask = g("input.context_mask");
  ASSERT_EQ(mask.shape(), golden_mask.shape());
  for (int64_t i = 0; i < mask.numel(); ++i) EXPECT_EQ(mask.data_as<uint8_t>()[i], golden_mask.data_as<uint8_t>()[i]) << i;
}

TEST_P(GoldenTest, StudentVelocityMatchesPyTorchAtEveryInterval) {
  const ReferenceRunner runner(*model_);
  const TensorMap context = runner.prologue(inputs_);
  const auto u_cases = cases("u_cases");
  ASSERT_GE(u_cases.size(), 3u);
  for (size_t i = 0; i < u_cases.size(); ++i) {
    const std::string id = "u." + std::to_string(i);
    std::vector<float> hidden;
    const std::vector<float> u = runner.velocity(context, g(id + ".x").to_f32(), u_cases[i][0], u_cases[i][1], &hidden);
    EXPECT_TRUE(all_close(u, g(id + ".velocity").to_f32(), kAtol, kRtol)) << id << " (t, r) = (" << u_cases[i][0] << ", " << u_cases[i][1] << ")";
    EXPECT_TRUE(all_close(hidden, g(id + ".hidden").to_f32(), kAtol, kRtol)) << id;
  }
}

TEST_P(GoldenTest, TeacherVelocityMatchesPyTorch) {
  const ReferenceRunner teacher(*model_, /*teacher=*/true);
  const TensorMap context = teacher.prologue(inputs_);
  const auto teacher_cases = cases("teacher_cases");
  ASSERT_FALSE(teacher_cases.empty());
  for (size_t i = 0; i < teacher_cases.size(); ++i) {
    const std::string id = "teacher." + std::to_string(i);
    const std::vector<float> u = teacher.velocity(context, g(id + ".x").to_f32(), teacher_cases[i][0], teacher_cases[i][1]);
    EXPECT_TRUE(all_close(u, g(id + ".velocity").to_f32(), kAtol, kRtol)) << id;
  }
}

TEST_P(GoldenTest, FixedBudgetRolloutsMatchPyTorch) {
  ReferenceRunner runner(*model_);
  const std::vector<int> budgets = nlohmann::json::parse(golden_->metadata().at("rollout_budgets")).get<std::vector<int>>();
  ASSERT_EQ(budgets, (std::vector<int>{1, 2, 4, 10}));
  for (int k : budgets) {
    const CallOutputs r = testing::run_call(runner, inputs_, testing::fixed_budget(k));
    const std::string id = "rollout." + std::to_string(k);
    EXPECT_EQ(r.view.evaluations, k);
    EXPECT_TRUE(all_close(r.preview, g(id + ".preview"), kAtol, kRtol)) << id;
    EXPECT_TRUE(all_close(r.action_normalized, g(id + ".action_normalized"), kAtol, kRtol)) << id;
    EXPECT_TRUE(all_close(r.action, g(id + ".action"), kAtol, kRtol)) << id;
  }
}

TEST_P(GoldenTest, SchedulerMatchesPyTorch) {
  const ReferenceRunner runner(*model_);
  const TensorMap context = runner.prologue(inputs_);
  std::vector<float> hidden;
  const std::vector<float> velocity = runner.velocity(context, inputs_.noise.to_f32(), 1.0, 0.0, &hidden);
  const ActionConfig& ac = model_->config.action;
  EXPECT_TRUE(all_close(velocity, g("preview.velocity").to_f32(), kAtol, kRtol));
  const TensorMap out = run_reference(runner.graphs().scheduler, model_->scheduler_weights,
                                      {{"action_hidden", Tensor::from_f32({ac.horizon, ac.hidden_dim}, hidden)},
                                       {"action_velocity", Tensor::from_f32({ac.horizon, ac.action_dim}, velocity)},
                                       {"state", g("input.state_normalized")},
                                       {"text", inputs_.text},
                                       {"text_mask", inputs_.text_mask}});
  EXPECT_TRUE(all_close(out.at("risk"), g("scheduler.risk"), kAtol, kRtol));
  EXPECT_TRUE(all_close(out.at("benefit"), g("scheduler.benefit"), kAtol, kRtol));
}

// Whole adaptive calls (preview -> scheduler -> K* -> recycling) on the cases make_goldens.py picked: K* = 1,
// an intermediate K and the fallback with the export's thresholds, and the fallback forced by thresholds no
// budget meets. K* must be the golden K* exactly, on the reference executor and on the compiled engine.
TEST_P(GoldenTest, AdaptivePolicyMatchesPyTorch) {
  const nlohmann::json cases = nlohmann::json::parse(golden_->metadata().at("adaptive_cases"));
  std::set<std::string> branches;
  for (const auto& c : cases) branches.insert(c.at("branch").get<std::string>());
  EXPECT_TRUE(branches.count("intermediate") && branches.count("forced_fallback")) << cases.dump();
  if (GetParam() != "small") {  // small's searched seeds reach no K* = 1; tiny's and tiny-libero's reach every branch
    EXPECT_TRUE(branches.count("one") && branches.count("fallback")) << cases.dump();
  }
  const std::filesystem::path bundle = dir_ / "m.wamb";
  convert_export(dir_ / "export", bundle, {});
  EngineSession engine(EngineModel::load(bundle, EngineOptions{std::nullopt, 2}));
  RunOptions adaptive;  // the default policy
  for (size_t i = 0; i < cases.size(); ++i) {
    const auto& c = cases[i];
    const std::string id = "adaptive." + std::to_string(i);
    Export model = *model_;
    const std::vector<std::string>& modalities = model.config.scheduler.modalities;
    for (size_t m = 0; m < modalities.size(); ++m)
      model.config.thresholds[modalities[m]] = {c.at("thresholds")[m].at("easy").get<double>(), c.at("thresholds")[m].at("hard").get<double>()};
    TensorMap given, generated;
    for (const char* key : {"noise", "text", "text_mask", "state", "obs_latent"}) given[key] = g(id + ".input." + key);
    const CallInputs in = complete_inputs(model.config, given, 0, generated);
    ReferenceRunner reference(model);
    const CallOutputs r = testing::run_call(reference, in, adaptive);
    const int golden_budget = c.at("budget").get<int>();
    EXPECT_EQ(r.view.budget, golden_budget) << id << " " << c.dump();
    EXPECT_EQ(r.view.evaluations, golden_budget) << id;
    EXPECT_TRUE(all_close(r.risk, g(id + ".risk"), kAtol, kRtol)) << id;
    EXPECT_TRUE(all_close(r.benefit, g(id + ".benefit"), kAtol, kRtol)) << id;
    EXPECT_TRUE(all_close(r.action_normalized, g(id + ".action_normalized"), kAtol, kRtol)) << id;
    if (c.at("branch") == "forced_fallback") continue;  // the bundle keeps the export's thresholds
    const CallOutputs e = testing::run_call(engine, in, adaptive);
    EXPECT_EQ(e.view.budget, golden_budget) << id << " engine";
    EXPECT_TRUE(all_close(e.action_normalized, g(id + ".action_normalized"), kAtol, kRtol)) << id << " engine";
  }
}

// Whole gate calls (appendix D) on the cases make_goldens.py picked for different ranges of N: the probe's
// metrics with the frames, N, and the complete N-step rerun. N must be the golden N exactly.
TEST_P(GoldenTest, GatePolicyMatchesPyTorch) {
  const nlohmann::json cases = nlohmann::json::parse(golden_->metadata().at("gate_cases"));
  ASSERT_GE(cases.size(), 2u) << cases.dump();  // at least two ranges of N
  const std::filesystem::path bundle = dir_ / "m.wamb";
  convert_export(dir_ / "export", bundle, {});
  EngineSession engine(EngineModel::load(bundle, EngineOptions{std::nullopt, 2}));
  ReferenceRunner reference(*model_);
  RunOptions gate;
  gate.policy.kind = Policy::Kind::gate;
  for (size_t i = 0; i < cases.size(); ++i) {
    const auto& c = cases[i];
    const std::string id = "gate." + std::to_string(i);
    TensorMap given, generated;
    for (const char* key : {"noise", "text", "text_mask", "state", "obs_latent", "frames"}) given[key] = g(id + ".input." + key);
    const CallInputs in = complete_inputs(model_->config, given, 0, generated);
    const int n = c.at("budget").get<int>();
    for (int executor = 0; executor < 2; ++executor) {
      const CallOutputs r = executor == 0 ? testing::run_call(reference, in, gate) : testing::run_call(engine, in, gate);
      const std::string where = id + (executor == 0 ? " reference" : " engine");
      EXPECT_EQ(r.view.budget, n) << where << " " << c.dump();
      EXPECT_EQ(r.view.evaluations, n == 1 ? 1 : 1 + n) << where;
      EXPECT_TRUE(all_close(r.action_normalized, g(id + ".action_normalized"), kAtol, kRtol)) << where;
    }
  }
}

// The compiled engine (f32 weights) on every ISA this host has: fixed budgets from the golden's inputs against
// PyTorch, with the tolerance of the reference executor. For tiny-libero this runs the kernels on A = 7 (the
// action encoder's K and the head's N), P = 8 and 98 video tokens (98 + H keys in every joint attention).
TEST_P(GoldenTest, EngineFixedBudgetRolloutsMatchPyTorchOnEveryIsa) {
  const std::filesystem::path bundle = dir_ / "m.wamb";
  convert_export(dir_ / "export", bundle, {});
  const std::vector<int> budgets = nlohmann::json::parse(golden_->metadata().at("rollout_budgets")).get<std::vector<int>>();
  for (kernels::Isa isa : kernels::supported_isas()) {
    EngineSession engine(EngineModel::load(bundle, EngineOptions{isa, 2}));
    for (int k : budgets) {
      const CallOutputs r = testing::run_call(engine, inputs_, testing::fixed_budget(k));
      const std::string id = "rollout." + std::to_string(k);
      const std::string where = id + " on " + std::string(kernels::isa_name(isa));
      EXPECT_EQ(r.view.evaluations, k) << where;
      EXPECT_TRUE(all_close(r.preview, g(id + ".preview"), kAtol, kRtol)) << where;
      EXPECT_TRUE(all_close(r.action_normalized, g(id + ".action_normalized"), kAtol, kRtol)) << where;
      EXPECT_TRUE(all_close(r.action, g(id + ".action"), kAtol, kRtol)) << where;
    }
  }
}

// Test names: Goldens/GoldenTest.X/tiny, .../small, .../tiny_libero.
INSTANTIATE_TEST_SUITE_P(Goldens, GoldenTest, ::testing::ValuesIn(golden_files()), [](const ::testing::TestParamInfo<std::string>& info) {
  std::string name = info.param;
  for (char& ch : name)
    if (!std::isalnum(static_cast<unsigned char>(ch))) ch = '_';
  return name;
});

}  // namespace
}  // namespace wam
