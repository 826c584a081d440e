// The motus graph builder (graph/builders/motus.h): its shapes and parameter counts at upstream's real size, and one
// evaluation against the PyTorch goldens (tests/reference/make_motus_goldens.py, format anystep-motus-goldens) three
// ways: the builder's graphs on the reference executor, the compiled graphs (graph/pipeline.h: hoisting, per-interval
// folding, fusion, the weight-layout pass) on the reference executor, and the compiled plans on every ISA this host
// has. The und stream is given shorter than the plan's maximum, padded with zero rows and its padded keys masked,
// which must be exact; K-step loops (upstream's Euler loop, the conditioning frame re-imposed) on the builder's graphs.
#include "graph/builders/motus.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <set>
#include <nlohmann/json.hpp>

#include "engine/arena.h"
#include "engine/plan.h"
#include "engine/reference_executor.h"
#include "graph/pipeline.h"
#include "importer/export.h"
#include "importer/safetensors.h"
#include "importer/synth.h"
#include "tests/kernels/kernel_test_util.h"
#include "tests/test_util.h"

namespace wam {
namespace {

using nlohmann::json;
using testing::all_close;

int64_t parameters(const ModelGraphs& g, const std::string& prefix, const std::string& except = "") {
  int64_t n = 0;
  std::set<std::string> seen;
  for (const Graph* graph : {&g.prologue, &g.step})
    for (ValueId id : graph->weights()) {
      const Value& v = graph->value(id);
      if (v.name.rfind(prefix, 0) == 0 && (except.empty() || v.name.find(except) == std::string::npos) && seen.insert(v.name).second)
        n += numel(v.shape);
    }
  return n;
}

// ../shared/specs/motus.md section 2: video 4999.8 M, action 641.5 M, und 253.5 M parameters (the action expert's
// pos_embedding is a buffer, not a parameter); the exact counts follow from its shapes.
TEST(MotusGraphs, FullSizeHasUpstreamsParameterCounts) {
  const ModelGraphs g = build_motus(motus_preset_config("full"));
  EXPECT_EQ(parameters(g, "video_model.wan_model."), 4999787712);
  EXPECT_EQ(parameters(g, "action_expert.", "pos_embedding"), 641527822);
  EXPECT_EQ(parameters(g, "und_expert."), 253493760);
  EXPECT_EQ(parameters(g, "action_expert.input_encoder.pos_embedding"), 22 * 1024);
}

TEST(MotusGraphs, StepReadsTheLatentsAndTheCallsContext) {
  const ModelConfig c = motus_preset_config("tiny");
  const ModelGraphs g = build_motus(c);
  auto shape_of = [](const Graph& graph, const std::string& name) {
    const ValueId id = graph.find(name);
    return id < 0 ? Shape{-1} : graph.value(id).shape;
  };
  EXPECT_EQ(shape_of(g.step, "video"), (Shape{8, 3, 4, 6}));  // frame 0 the conditioning latent, 2 predicted
  EXPECT_EQ(shape_of(g.step, "x"), (Shape{8, 14}));
  EXPECT_EQ(shape_of(g.step, "vlm_mask"), (Shape{6}));
  EXPECT_EQ(g.step.value(g.step.find("vlm_mask")).dtype, DType::U8);
  EXPECT_EQ(shape_of(g.step, "joint_mask"), (Shape{18 + 11 + 6}));  // video, [state ; 8 actions ; 2 registers], und
  auto outputs = [](const Graph& graph) {
    std::map<std::string, Shape> out;
    for (const auto& [name, id] : graph.outputs()) out[name] = graph.value(id).shape;
    return out;
  };
  EXPECT_EQ(outputs(g.prologue), (std::map<std::string, Shape>{{"video_context", {8, 32}}, {"und_tokens", {6, 16}}, {"state_token", {1, 24}}}));
  EXPECT_EQ(outputs(g.step), (std::map<std::string, Shape>{{"velocity", {8, 14}}, {"video_velocity", {8, 3, 4, 6}},
                                                           {"hidden", {8, 24}}, {"video_hidden", {18, 32}}}));
  // The step reads what the prologue makes under the same names.
  for (const auto& [name, shape] : outputs(g.prologue)) EXPECT_EQ(shape_of(g.step, name), shape) << name;
  EXPECT_TRUE(testing::throws_with([] { build_motus(preset_config("tiny")); }, {"build_motus: family is 'fastwam'"}));
}

// The golden files of the motus format, by file stem.
std::vector<std::string> motus_goldens() {
  std::vector<std::string> out;
  for (const auto& entry : std::filesystem::directory_iterator(WAM_GOLDEN_DIR)) {
    if (entry.path().extension() != ".safetensors") continue;
    const SafetensorsFile file = SafetensorsFile::open(entry.path());
    auto it = file.metadata().find("format");
    if (it != file.metadata().end() && it->second == "anystep-motus-goldens") out.push_back(entry.path().stem().string());
  }
  std::sort(out.begin(), out.end());
  return out;
}

TEST(MotusGoldenFiles, TinyAndSmallAreThere) { EXPECT_EQ(motus_goldens(), (std::vector<std::string>{"motus-small", "motus-tiny"})); }

class MotusGolden : public ::testing::TestWithParam<std::string> {
 protected:
  void SetUp() override {
    golden_ = std::make_unique<SafetensorsFile>(SafetensorsFile::open(std::string(WAM_GOLDEN_DIR) + "/" + GetParam() + ".safetensors"));
    const auto& meta = golden_->metadata();
    SynthOptions o;
    o.family = "motus";
    o.preset = meta.at("export");
    o.seed = std::stoull(meta.at("export_seed"));
    synthesize_export(dir_ / "export", o);
    ex_ = std::make_unique<Export>(load_export(dir_ / "export"));
    graphs_ = build_motus(ex_->config);
  }

  Tensor golden(const std::string& name) const { return Tensor::from_f32(golden_->tensor(name).shape(), golden_->tensor(name).to_f32()); }
  std::vector<double> meta_list(const std::string& key) const { return json::parse(golden_->metadata().at(key)).get<std::vector<double>>(); }

  // The call's context as the graphs take it: the VLM features padded with zero rows to vlm_max_len, and the mask
  // of the rows given.
  TensorMap context(const std::string& features) const {
    const ModelConfig& c = ex_->config;
    const Tensor f = golden(features);
    std::vector<float> padded(size_t(c.vlm_max_len * c.und.vlm_input_dim), 0.0f);
    const std::vector<float> given = f.to_f32();
    std::copy(given.begin(), given.end(), padded.begin());
    Tensor mask = Tensor::zeros(DType::U8, {c.vlm_max_len});
    std::fill_n(mask.mutable_data_as<uint8_t>(), f.dim(0), uint8_t(1));
    return {{"text", golden("input.text")}, {"state", golden("input.state_normalized")}, {"vlm_mask", mask},
            {"vlm_features", Tensor::from_f32({c.vlm_max_len, c.und.vlm_input_dim}, padded)}};
  }

  // One evaluation's cases: (golden prefix, t, the features it used).
  std::vector<std::tuple<std::string, double, std::string>> cases() const {
    std::vector<std::tuple<std::string, double, std::string>> out;
    const std::vector<double> ts = meta_list("u_cases");
    for (size_t i = 0; i < ts.size(); ++i) out.emplace_back(cat("u.", i), ts[i], "input.vlm_features");
    out.emplace_back("u_full", json::parse(golden_->metadata().at("u_full_t")).get<double>(), "input.vlm_features_full");
    return out;
  }

  void expect_outputs(const TensorMap& got, const std::string& prefix, double atol, double rtol, const std::string& what) const {
    for (const char* name : {"velocity", "video_velocity", "hidden", "video_hidden"})
      EXPECT_TRUE(all_close(got.at(name), golden(prefix + "." + name), atol, rtol)) << what << " " << prefix << "." << name;
  }

  testing::TempDir dir_;
  std::unique_ptr<SafetensorsFile> golden_;
  std::unique_ptr<Export> ex_;
  ModelGraphs graphs_;
};

TensorMap with(TensorMap a, const TensorMap& b) {
  for (const auto& [name, t] : b) a[name] = t;
  return a;
}

TEST_P(MotusGolden, BuildersGraphsOnTheReferenceExecutorEqualPyTorch) {
  for (const auto& [prefix, t, features] : cases()) {
    const TensorMap call = context(features);
    const TensorMap pro = run_reference(graphs_.prologue, ex_->weights, call);
    const TensorMap step_in = with(with(call, pro), {{"video", golden(prefix + ".video")}, {"x", golden(prefix + ".x")},
                                                    {"t", Tensor::from_f32({1}, {float(t)})}});
    expect_outputs(run_reference(graphs_.step, ex_->weights, step_in), prefix, testing::kAtol, testing::kRtol, "builder");
  }
}

// The padded und rows change nothing of the others: the same call with the und stream at full length but its last
// rows masked gives the same velocities as giving those rows other values.
TEST_P(MotusGolden, PaddedUndRowsAreMaskedOut) {
  const auto [prefix, t, features] = cases()[0];
  TensorMap call = context(features);
  const TensorMap step_base = {{"video", golden(prefix + ".video")}, {"x", golden(prefix + ".x")}, {"t", Tensor::from_f32({1}, {float(t)})}};
  const TensorMap a = run_reference(graphs_.step, ex_->weights, with(with(call, run_reference(graphs_.prologue, ex_->weights, call)), step_base));
  std::vector<float> noisy = call.at("vlm_features").to_f32();
  const int64_t given = golden(features).dim(0), width = ex_->config.und.vlm_input_dim;
  ASSERT_LT(given, ex_->config.vlm_max_len);
  for (size_t i = size_t(given * width); i < noisy.size(); ++i) noisy[i] = float(i % 7) - 3.0f;
  call["vlm_features"] = Tensor::from_f32(call.at("vlm_features").shape(), noisy);
  const TensorMap b = run_reference(graphs_.step, ex_->weights, with(with(call, run_reference(graphs_.prologue, ex_->weights, call)), step_base));
  for (const char* name : {"velocity", "video_velocity"}) EXPECT_EQ(a.at(name).to_f32(), b.at(name).to_f32()) << name;
}

// Upstream's loop: K Euler steps at t_i = 1 - i/K, frame 0 := the conditioning latent in the initial state and after
// every update.
TEST_P(MotusGolden, KStepLoopsEqualPyTorch) {
  const ModelConfig& c = ex_->config;
  const TensorMap call = context("input.vlm_features");
  const TensorMap pro = run_reference(graphs_.prologue, ex_->weights, call);
  const std::vector<float> cond = golden("input.obs_latent").to_f32();
  const int64_t frame = c.latent_h * c.latent_w, frames = c.latent_frames();
  auto reimpose = [&](std::vector<float>& z) {
    for (int64_t ch = 0; ch < c.video.in_dim; ++ch) std::copy_n(cond.begin() + ch * frame, frame, z.begin() + ch * frames * frame);
  };
  for (double k : meta_list("rollout_budgets")) {
    const int K = int(k);
    std::vector<float> z = golden("input.video_noise").to_f32(), x = golden("input.noise").to_f32();
    reimpose(z);
    for (int i = 0; i < K; ++i) {
      const double t = 1.0 - double(i) / K, r = 1.0 - double(i + 1) / K;
      const TensorMap out = run_reference(graphs_.step, ex_->weights,
                                          with(with(call, pro), {{"video", Tensor::from_f32(golden("input.video_noise").shape(), z)},
                                                                 {"x", Tensor::from_f32(golden("input.noise").shape(), x)},
                                                                 {"t", Tensor::from_f32({1}, {float(t)})}}));
      const std::vector<float> vz = out.at("video_velocity").to_f32(), vx = out.at("velocity").to_f32();
      for (size_t j = 0; j < z.size(); ++j) z[j] = float(z[j] - (t - r) * vz[j]);
      for (size_t j = 0; j < x.size(); ++j) x[j] = float(x[j] - (t - r) * vx[j]);
      reimpose(z);
    }
    const std::string p = cat("rollout.", K);
    EXPECT_TRUE(all_close(x, golden(p + ".action_normalized").to_f32(), testing::kAtol, testing::kRtol)) << p;
    EXPECT_TRUE(all_close(z, golden(p + ".video_latent").to_f32(), testing::kAtol, testing::kRtol)) << p;
  }
}

// What compile_model makes of the graphs: the instruction's stage, the prologue, one step per interval.
struct Compiled {
  CompiledModel model;
  TensorMap weights;  // every weight of it, the derived ones computed
};

Compiled compile(const Export& ex) {
  CompileOptions o;
  o.budgets = {1, 2, 4, 10};
  Compiled c{compile_model(ex.config, build_motus(ex.config), ex.all_weights(), o,
                           [](const Graph& g, const TensorMap& w, const TensorMap& in) { return run_reference(g, w, in); }),
             {}};
  c.weights = c.model.resolve_weights();
  return c;
}

size_t interval_at(const CompiledModel& m, double t) {
  for (size_t i = 0; i < m.intervals.size(); ++i)
    if (std::fabs(m.intervals[i].t - t) < 1e-9) return i;
  ADD_FAILURE() << "no compiled interval at t = " << t;
  return 0;
}

TEST_P(MotusGolden, CompiledGraphsOnTheReferenceExecutorEqualPyTorch) {
  const Compiled c = compile(*ex_);
  EXPECT_GT(c.model.report.at("layout.weights"), 0);   // the einsum q/k/v as derived weights
  EXPECT_GT(c.model.report.at("hoisted.nodes"), 0);
  // What depends on the call alone reaches the step as an input: every layer's cross-attention K/V and layer 0's und
  // q/k/v (its und tokens are the prologue's); layer 1's und keys depend on the step (they saw video and action keys).
  auto role_in_step = [&](const std::string& name) {
    const Graph& step = c.model.steps.front();
    return step.find(name) < 0 ? std::string("absent") : std::string(role_name(step.value(step.find(name)).role));
  };
  const int64_t last = ex_->config.video.num_layers - 1;
  EXPECT_EQ(role_in_step(cat("video_model.wan_model.blocks.", last, ".cross_attn.norm_k:out")), "input");
  EXPECT_EQ(role_in_step(cat("video_model.wan_model.blocks.", last, ".cross_attn.v:out")), "input");
  EXPECT_EQ(role_in_step("und_expert.blocks.0.wan_und_norm_k:out"), "input");
  EXPECT_EQ(role_in_step("und_expert.blocks.0.wan_und_qkv:v:out"), "input");
  EXPECT_EQ(role_in_step("und_expert.blocks.1.wan_und_norm_k:out"), "activation");
  for (const auto& [prefix, t, features] : cases()) {
    TensorMap avail = context(features);
    avail = with(avail, run_reference(c.model.instruction, c.weights, avail));
    avail = with(avail, run_reference(c.model.prologue, c.weights, avail));
    avail = with(avail, {{"video", golden(prefix + ".video")}, {"x", golden(prefix + ".x")}});
    expect_outputs(run_reference(c.model.steps[interval_at(c.model, t)], c.weights, avail), prefix, testing::kAtol, testing::kRtol,
                   "compiled");
  }
}

TEST_P(MotusGolden, CompiledPlansOnEveryIsaEqualPyTorch) {
  const Compiled c = compile(*ex_);
  for (kernels::Isa isa : testing::all_isas()) {
    if (!kernels::isa_supported(isa)) continue;
    for (DType dtype : {DType::F32, DType::BF16}) {
      const std::string what = cat(kernels::isa_name(isa), " ", dtype_name(dtype));
      const bool bf16 = dtype == DType::BF16;
      WeightStorePacked weights(c.weights, dtype);
      ThreadPool pool(2);
      const PlanOptions options{dtype, isa, pool.threads(), {}};
      auto instruction = Plan::build(c.model.instruction, weights, options);
      auto prologue = Plan::build(c.model.prologue, weights, options);
      Arena arena;
      for (const auto& [prefix, t, features] : cases()) {
        TensorMap avail = context(features);
        avail = with(avail, run_plan(*instruction, avail, arena, pool));
        avail = with(avail, run_plan(*prologue, avail, arena, pool));
        avail = with(avail, {{"video", golden(prefix + ".video")}, {"x", golden(prefix + ".x")}});
        auto step = Plan::build(c.model.steps[interval_at(c.model, t)], weights, options);
        expect_outputs(run_plan(*step, avail, arena, pool), prefix, bf16 ? testing::kBf16Atol : testing::kAtol,
                       bf16 ? testing::kBf16Rtol : testing::kRtol, what);
      }
    }
  }
}

INSTANTIATE_TEST_SUITE_P(Goldens, MotusGolden, ::testing::ValuesIn(motus_goldens()), [](const ::testing::TestParamInfo<std::string>& info) {
  std::string name = info.param;
  std::replace(name.begin(), name.end(), '-', '_');
  return name;
});

}  // namespace
}  // namespace wam
