// Teacher-only models (the released FastWAM checkpoints: the base model alone, no adapter, no interval branch,
// no scheduler): they import, compile into the main prologue and step plans, and run fixed:K, which is
// upstream's K-step Euler call; the adaptive policy is refused naming the missing scheduler, and the default
// policy is fixed with the largest budget.
#include <gmock/gmock.h>

#include <fstream>
#include <nlohmann/json.hpp>

#include "base/error.h"
#include "graph/schedule.h"
#include "importer/config.h"
#include "importer/synth.h"
#include "runtime/bundle.h"
#include "runtime/engine_runner.h"
#include "runtime/reference_runner.h"
#include "tests/runtime/run_util.h"
#include "tests/test_util.h"
#include "wam/wam.h"
#include "wam/wam.hpp"

namespace wam {
namespace {

namespace fs = std::filesystem;
using ::testing::HasSubstr;
using testing::all_close;
using testing::fixed_budget;
using testing::run_call;
using testing::throws_with;

nlohmann::json read_json(const fs::path& path) {
  std::ifstream in(path);
  return nlohmann::json::parse(in);
}

void write_json(const fs::path& path, const nlohmann::json& j) { std::ofstream(path) << j.dump(2) << "\n"; }

std::string file_bytes(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

class TeacherOnlyTest : public ::testing::Test {
 protected:
  // Made once, by the first test: in SetUp, so that a failure fails the test (from SetUpTestSuite it would
  // only mark the tests skipped).
  void SetUp() override {
    if (dir_) return;
    dir_ = new testing::TempDir();
    SynthOptions o;
    o.preset = "tiny";
    synthesize_export(*dir_ / "student", o);
    o.teacher_only = true;  // what scripts/import-fastwam writes for a release, with a source as it records one
    synthesize_export(*dir_ / "teacher", o);
    nlohmann::json config = read_json(*dir_ / "teacher" / "config.json");
    config["source"] = {{"converter", "teacher_only_test"}, {"step", 7}, {"stats_keys", {"global_mean", "global_std"}}};
    write_json(*dir_ / "teacher" / "config.json", config);
    ConvertOptions co;
    convert_export(*dir_ / "teacher", *dir_ / "teacher.wamb", co);
  }
  static void TearDownTestSuite() { delete dir_; }
  static fs::path path(const std::string& name) { return *dir_ / name; }
  static testing::TempDir* dir_;
};
testing::TempDir* TeacherOnlyTest::dir_ = nullptr;

TEST_F(TeacherOnlyTest, SynthWritesTheStudentsBaseModelAlone) {
  EXPECT_FALSE(fs::exists(path("teacher") / "adapter"));
  EXPECT_FALSE(fs::exists(path("teacher") / "scheduler.safetensors"));
  EXPECT_EQ(file_bytes(path("teacher") / "model.safetensors"), file_bytes(path("student") / "model.safetensors"));
  EXPECT_EQ(file_bytes(path("teacher") / "stats.json"), file_bytes(path("student") / "stats.json"));
  const nlohmann::json config = read_json(path("teacher") / "config.json");
  for (const char* key : {"interval", "scheduler", "thresholds"}) EXPECT_FALSE(config.contains(key)) << key;
  EXPECT_EQ(config.at("synth").at("teacher_only"), true);
  SynthOptions o;
  o.teacher_only = true;
  o.lora_rank = 8;
  testing::TempDir dir;
  EXPECT_TRUE(throws_with([&] { synthesize_export(dir / "x", o); }, {"--lora-rank", "no adapter"}));
}

TEST_F(TeacherOnlyTest, ImportsWithoutAdapterSchedulerOrInterval) {
  const Export ex = load_export(path("teacher"));
  EXPECT_TRUE(ex.config.teacher_only());
  EXPECT_FALSE(ex.config.has_interval);
  EXPECT_FALSE(ex.config.has_scheduler);
  EXPECT_TRUE(ex.adapter.lora.empty());
  EXPECT_TRUE(ex.scheduler_weights.empty());
  EXPECT_EQ(ex.lora_expected, 0);
  // The provenance is kept as written, and written back by config_to_json.
  EXPECT_EQ(nlohmann::json::parse(ex.config.source).at("step"), 7);
  const ModelConfig again = parse_config(config_to_json(ex.config));
  EXPECT_TRUE(again.teacher_only());
  EXPECT_EQ(again.source, ex.config.source);
  // The student's and the teacher's graphs of a teacher-only model are the same model.
  EXPECT_EQ(ex.student_graphs().step.nodes().size(), ex.teacher_graphs().step.nodes().size());
  EXPECT_TRUE(ex.student_graphs().scheduler.nodes().empty());
}

TEST_F(TeacherOnlyTest, AStrayOrIncompletePartIsRefusedByName) {
  testing::TempDir dir;
  fs::copy(path("teacher"), dir / "t");
  fs::copy_file(path("student") / "scheduler.safetensors", dir / "t" / "scheduler.safetensors");
  EXPECT_TRUE(throws_with([&] { load_export(dir / "t"); }, {"scheduler.safetensors", "no scheduler section"}));
  fs::remove(dir / "t" / "scheduler.safetensors");

  fs::create_directories(dir / "t" / "adapter");
  EXPECT_TRUE(throws_with([&] { load_export(dir / "t"); }, {"adapter_model.safetensors", "missing"}));
  fs::remove_all(dir / "t" / "adapter");

  nlohmann::json config = read_json(path("teacher") / "config.json");
  config["thresholds"] = {{"action", {{"easy", 0.5}, {"hard", 0.7}}}};
  write_json(dir / "t" / "config.json", config);
  EXPECT_TRUE(throws_with([&] { load_export(dir / "t"); }, {"thresholds", "without a scheduler section"}));

  config = read_json(path("teacher") / "config.json");
  config["source"] = {{"nested", {{"a", 1}}}};
  write_json(dir / "t" / "config.json", config);
  EXPECT_TRUE(throws_with([&] { load_export(dir / "t"); }, {"source.nested", "expected a string, number"}));

  // An interval section needs the interval embedding's weights, which a base model does not have.
  config = read_json(path("teacher") / "config.json");
  config["interval"] = {{"gate", 0.5}};
  write_json(dir / "t" / "config.json", config);
  EXPECT_TRUE(throws_with([&] { load_export(dir / "t"); }, {"missing", "interval_embedding"}));
}

TEST_F(TeacherOnlyTest, TheBundleHasNoSchedulerAndTheMainPlansAreTheTeacher) {
  const Bundle b = Bundle::open(path("teacher.wamb"));
  EXPECT_FALSE(b.has_scheduler());
  EXPECT_TRUE(b.config().teacher_only());
  EXPECT_FALSE(b.manifest().at("graphs").contains("scheduler"));
  const auto model = EngineModel::load(path("teacher.wamb"), EngineOptions{});
  EXPECT_FALSE(model->has_scheduler());
  EXPECT_TRUE(throws_with([&] { model->scheduler(); }, {"has no scheduler", "teacher-only"}));
}

// fixed:K on a teacher is upstream's K-step infer_action: x_{i+1} = x_i + (sigma_{i+1} - sigma_i) v(x_i, sigma_i)
// from x_1 = noise (docs/fastwam.md); the preview recycling of a student reduces to its first Euler step.
TEST_F(TeacherOnlyTest, FixedKIsTheKStepEulerCallOfTheBaseModelOnEveryExecutor) {
  const Export teacher = load_export(path("teacher"));
  const Export student = load_export(path("student"));
  TensorMap generated;
  const CallInputs in = complete_inputs(teacher.config, {}, 3, generated, false);
  ReferenceRunner reference(teacher);
  ReferenceRunner students_teacher(student, /*teacher=*/true);
  const auto engine_model = EngineModel::load(path("teacher.wamb"), EngineOptions{});
  EngineSession engine(engine_model);
  const TensorMap context = reference.prologue(in);
  for (int k : {1, 2, 4, 10}) {
    std::vector<float> x = in.noise.to_f32();
    const std::vector<double> sigma = schedule_sigmas(k, teacher.config.shift);
    for (int i = 0; i < k; ++i) {
      const std::vector<float> v = reference.velocity(context, x, sigma[size_t(i)], sigma[size_t(i)]);
      for (size_t j = 0; j < x.size(); ++j) x[j] = float(double(x[j]) + (sigma[size_t(i) + 1] - sigma[size_t(i)]) * double(v[j]));
    }
    const CallOutputs ref = run_call(reference, in, fixed_budget(k));
    const CallOutputs eng = run_call(engine, in, fixed_budget(k));
    const CallOutputs base = run_call(students_teacher, in, fixed_budget(k));
    EXPECT_TRUE(all_close(ref.action_normalized.to_f32(), x, 1e-6, 1e-5)) << "K " << k;
    EXPECT_TRUE(all_close(eng.action_normalized, ref.action_normalized, testing::kAtol, testing::kRtol)) << "K " << k;
    EXPECT_TRUE(all_close(eng.action, ref.action, testing::kAtol, testing::kRtol)) << "K " << k;
    // The same base weights as the student's teacher (its adapters and interval branch off).
    EXPECT_TRUE(all_close(base.action_normalized, ref.action_normalized, 1e-6, 1e-5)) << "K " << k;
    EXPECT_EQ(eng.view.evaluations, k);
    EXPECT_EQ(eng.view.policy.name(), "fixed:" + std::to_string(k));
  }
}

TEST_F(TeacherOnlyTest, TheDefaultPolicyIsFixedTenAndAdaptiveIsRefused) {
  const Export teacher = load_export(path("teacher"));
  TensorMap generated;
  const CallInputs in = complete_inputs(teacher.config, {}, 1, generated, false);
  const auto engine_model = EngineModel::load(path("teacher.wamb"), EngineOptions{});
  EngineSession engine(engine_model);
  ReferenceRunner reference(teacher);

  const CallOutputs by_default = run_call(engine, in, RunOptions{});
  EXPECT_EQ(by_default.view.policy.name(), "fixed:10");
  EXPECT_EQ(by_default.view.budget, 10);
  EXPECT_EQ(by_default.view.evaluations, 10);
  const CallOutputs ten = run_call(engine, in, fixed_budget(10));
  EXPECT_EQ(by_default.action.to_f32(), ten.action.to_f32());
  EXPECT_EQ(run_call(reference, in, RunOptions{}).view.policy.name(), "fixed:10");
  // No scheduler: nothing to report as risk or benefit.
  for (const auto& [name, t] : by_default.tensors()) EXPECT_TRUE(name != "risk" && name != "benefit") << name;

  RunOptions adaptive;
  adaptive.policy = Policy::parse("adaptive");
  for (auto run : std::vector<std::function<void()>>{[&] { run_call(engine, in, adaptive); },
                                                      [&] { run_call(reference, in, adaptive); }})
    EXPECT_TRUE(throws_with(run, {"adaptive policy", "no scheduler", "teacher-only", "fixed:10"}));

  // A bundle compiled for fewer budgets defaults to its largest.
  ConvertOptions co;
  co.budgets = {1, 2, 4};
  testing::TempDir dir;
  convert_export(path("teacher"), dir / "k4.wamb", co);
  EngineSession k4(EngineModel::load(dir / "k4.wamb", EngineOptions{}));
  EXPECT_EQ(run_call(k4, in, RunOptions{}).view.budget, 4);
}

TEST_F(TeacherOnlyTest, TheEmbeddingApisSayWhatTheModelIs) {
  const auto model = Model::load(path("teacher.wamb").string());
  EXPECT_TRUE(model->info().teacher_only);
  EXPECT_FALSE(model->info().has_scheduler);
  EXPECT_EQ(model->info().default_policy, "fixed:10");
  EXPECT_TRUE(model->info().modalities.empty());

  wam_model* m = nullptr;
  ASSERT_EQ(wam_model_load(path("teacher.wamb").c_str(), nullptr, 0, &m), WAM_OK) << wam_last_error();
  wam_model_info info;
  ASSERT_EQ(wam_model_get_info(m, &info), WAM_OK);
  EXPECT_EQ(info.teacher_only, 1);
  EXPECT_EQ(info.has_scheduler, 0);
  EXPECT_STREQ(info.default_policy, "fixed:10");
  EXPECT_EQ(info.modality_count, 0u);
  wam_session* s = nullptr;
  ASSERT_EQ(wam_session_create(m, &s), WAM_OK);
  const Export teacher = load_export(path("teacher"));
  TensorMap generated;
  const CallInputs in = complete_inputs(teacher.config, {}, 1, generated, false);
  const Inputs v = input_views(in);
  wam_inputs ci{};
  ci.noise = v.noise.data(), ci.noise_count = v.noise.size();
  ci.text = v.text.data(), ci.text_count = v.text.size();
  ci.state = v.state.data(), ci.state_count = v.state.size();
  ci.obs_latent = v.obs_latent.data(), ci.obs_latent_count = v.obs_latent.size();
  std::vector<float> action(v.noise.size());
  wam_outputs co{};
  co.action = action.data(), co.action_count = action.size();
  ASSERT_EQ(wam_session_run(s, &ci, &co, nullptr), WAM_OK) << wam_last_error();
  EXPECT_EQ(co.budget, 10);
  wam_run_options adaptive{};
  adaptive.policy = "adaptive";
  EXPECT_EQ(wam_session_run(s, &ci, &co, &adaptive), WAM_ERROR_INVALID_ARGUMENT);
  EXPECT_THAT(wam_last_error(), HasSubstr("no scheduler"));
  wam_session_free(s);
  wam_model_free(m);
}

}  // namespace
}  // namespace wam
