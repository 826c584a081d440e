// The fastwam graph builder (docs/fastwam.md): the interfaces of the prologue, step and scheduler graphs, the
// LoRA side paths, the teacher variant, and the size of the real action expert.
#include <gtest/gtest.h>

#include <algorithm>
#include <set>
#include <string>

#include "base/error.h"
#include "graph/builders/fastwam.h"
#include "importer/synth.h"

namespace wam {
namespace {

bool starts_with(const std::string& s, const std::string& prefix) { return s.rfind(prefix, 0) == 0; }

const Value* output(const Graph& g, const std::string& name) {
  for (const auto& [n, id] : g.outputs())
    if (n == name) return &g.value(id);
  return nullptr;
}

std::set<std::string> input_names(const Graph& g) {
  std::set<std::string> names;
  for (ValueId id : g.inputs()) names.insert(g.value(id).name);
  return names;
}

std::set<std::string> output_names(const Graph& g) {
  std::set<std::string> names;
  for (const auto& [n, id] : g.outputs()) names.insert(n);
  return names;
}

std::set<std::string> node_names(const Graph& g) {
  std::set<std::string> names;
  for (const Node& n : g.nodes()) names.insert(n.name);
  return names;
}

std::set<std::string> weight_names(const Graph& g) {
  std::set<std::string> names;
  for (ValueId id : g.weights()) names.insert(g.value(id).name);
  return names;
}

std::set<std::string> minus(const std::set<std::string>& a, const std::set<std::string>& b) {
  std::set<std::string> out;
  std::set_difference(a.begin(), a.end(), b.begin(), b.end(), std::inserter(out, out.end()));
  return out;
}

void expect_input(const Graph& g, const std::string& name, DType dtype, const Shape& shape) {
  const ValueId id = g.find(name);
  ASSERT_GE(id, 0) << g.name() << " lacks input " << name;
  EXPECT_EQ(g.value(id).role, Role::Input) << name;
  EXPECT_EQ(g.value(id).dtype, dtype) << name;
  EXPECT_EQ(g.value(id).shape, shape) << name;
}

void expect_output(const Graph& g, const std::string& name, const Shape& shape) {
  const Value* v = output(g, name);
  ASSERT_NE(v, nullptr) << g.name() << " lacks output " << name;
  EXPECT_EQ(v->shape, shape) << name;
}

class FastWamTiny : public ::testing::Test {
 protected:
  const ModelConfig c = preset_config("tiny");
};

// The prologue runs once per call: the embedded contexts, the video prefix pass and its per-layer K/V. (The
// action expert's cross-attention K/V are computed in the step, as upstream does; the compiler hoists them.)
TEST_F(FastWamTiny, PrologueInterface) {
  const ModelGraphs g = build_fastwam(c, {});
  const Graph& p = g.prologue;
  EXPECT_EQ(p.name(), "prologue");
  EXPECT_EQ(input_names(p), (std::set<std::string>{"text", "context_mask", "state", "obs_latent"}));
  expect_input(p, "text", DType::F32, {c.text_len, c.video.text_dim});
  expect_input(p, "context_mask", DType::U8, {c.text_len + 1});
  expect_input(p, "state", DType::F32, {c.proprio_dim});
  expect_input(p, "obs_latent", DType::F32, {c.video.in_dim, 1, c.latent_h, c.latent_w});

  std::set<std::string> expected = {"video_head", "action_context"};
  const int64_t nv = c.video_tokens(), nc = c.context_tokens();
  for (int64_t n = 0; n < c.video.num_layers; ++n) {
    const std::string id = std::to_string(n);
    expected.insert({"video." + id + ".k", "video." + id + ".v"});
    expect_output(p, "video." + id + ".k", {nv, c.video.attn_dim()});
    expect_output(p, "video." + id + ".v", {nv, c.video.attn_dim()});
  }
  EXPECT_EQ(output_names(p), expected);
  expect_output(p, "action_context", {nc, c.action.hidden_dim});
  const auto& ps = c.video.patch_size;
  expect_output(p, "video_head", {nv, c.video.out_dim * ps[0] * ps[1] * ps[2]});
  EXPECT_EQ(p.value(p.find("mixtures.video.patch_embedding.weight")).shape, (Shape{c.video.hidden_dim, c.video.in_dim, ps[0], ps[1], ps[2]}));
  for (const std::string& w : weight_names(p))
    EXPECT_TRUE(!starts_with(w, "mixtures.action.") || starts_with(w, "mixtures.action.text_embedding.")) << w;
}

TEST_F(FastWamTiny, StepInterface) {
  const ModelGraphs g = build_fastwam(c, {});
  const Graph& s = g.step;
  EXPECT_EQ(s.name(), "step");
  std::set<std::string> expected = {"x", "t", "r", "context_mask", "action_context"};
  const int64_t nv = c.video_tokens(), nc = c.context_tokens(), w = c.action.attn_dim();
  for (int64_t n = 0; n < c.action.num_layers; ++n) {
    const std::string id = std::to_string(n);
    for (const char* suffix : {".k", ".v"}) {
      expected.insert("video." + id + suffix);
      expect_input(s, "video." + id + suffix, DType::F32, {nv, w});
    }
    // The layer's cross-attention K/V come from the embedded context.
    const std::string ca = "mixtures.action.blocks." + id + ".cross_attn.";
    EXPECT_EQ(s.value(s.find(ca + "k.weight")).shape, (Shape{w, c.action.hidden_dim}));
    EXPECT_EQ(s.value(s.find(ca + "v.weight")).shape, (Shape{w, c.action.hidden_dim}));
  }
  EXPECT_EQ(input_names(s), expected);
  expect_input(s, "x", DType::F32, {c.action.horizon, c.action.action_dim});
  expect_input(s, "t", DType::F32, {1});
  expect_input(s, "r", DType::F32, {1});
  expect_input(s, "context_mask", DType::U8, {nc});
  expect_input(s, "action_context", DType::F32, {nc, c.action.hidden_dim});
  EXPECT_EQ(output_names(s), (std::set<std::string>{"velocity", "hidden"}));
  expect_output(s, "velocity", {c.action.horizon, c.action.action_dim});
  expect_output(s, "hidden", {c.action.horizon, c.action.hidden_dim});
  // The student's interval branch.
  EXPECT_GE(s.find("mixtures.action.interval_embedding.0.weight"), 0);
  EXPECT_GE(s.find("mixtures.action.interval_embedding.2.weight"), 0);
}

TEST_F(FastWamTiny, SchedulerInterface) {
  const ModelGraphs g = build_fastwam(c, {});
  const Graph& s = g.scheduler;
  EXPECT_EQ(input_names(s), (std::set<std::string>{"action_hidden", "action_velocity", "state", "text", "text_mask"}));
  expect_input(s, "action_hidden", DType::F32, {c.action.horizon, c.action.hidden_dim});
  expect_input(s, "action_velocity", DType::F32, {c.action.horizon, c.action.action_dim});
  expect_input(s, "state", DType::F32, {c.proprio_dim});
  expect_input(s, "text", DType::F32, {c.text_len, c.action.text_dim});
  expect_input(s, "text_mask", DType::U8, {c.text_len});
  const int64_t M = static_cast<int64_t>(c.scheduler.modalities.size());
  const int64_t B = static_cast<int64_t>(c.budgets.size());
  EXPECT_EQ(output_names(s), (std::set<std::string>{"risk", "benefit"}));
  expect_output(s, "risk", {M});
  expect_output(s, "benefit", {B, M});
  EXPECT_EQ(s.value(s.find("budget_queries")).shape, (Shape{B, c.scheduler.width}));
  EXPECT_EQ(s.value(s.find("group_embedding")).shape, (Shape{4, c.scheduler.width}));
  const auto groups = fastwam_feature_groups(c);
  ASSERT_EQ(groups.size(), 4u);
  EXPECT_EQ(groups[0], (std::pair<std::string, int64_t>{"action_hidden", 2 * c.action.hidden_dim}));
  EXPECT_EQ(groups[3].first, "instruction");
}

TEST_F(FastWamTiny, FeaturesGraphHasTheSchedulersInputsAndOneOutputPerGroup) {
  const ModelGraphs g = build_fastwam(c, {});
  const Graph f = build_fastwam_features(c);
  EXPECT_EQ(input_names(f), input_names(g.scheduler));
  for (ValueId id : f.inputs()) expect_input(f, f.value(id).name, f.value(id).dtype, g.scheduler.value(g.scheduler.find(f.value(id).name)).shape);
  std::set<std::string> expected;
  for (const auto& [group, dim] : fastwam_feature_groups(c)) {
    expected.insert("features." + group);
    expect_output(f, "features." + group, {dim});
  }
  EXPECT_EQ(output_names(f), expected);
  EXPECT_TRUE(f.weights().empty());  // nothing of the scheduler's network
}

TEST_F(FastWamTiny, FeaturesGraphWithoutAScheduler) {
  ModelConfig teacher = c;
  teacher.has_scheduler = false;
  teacher.has_interval = false;
  const ModelGraphs g = build_fastwam(teacher, {});
  EXPECT_TRUE(g.scheduler.nodes().empty());
  EXPECT_EQ(output_names(build_fastwam_features(teacher)).size(), fastwam_feature_groups(teacher).size());
}

TEST_F(FastWamTiny, LoraAddsExactlyTheSidePath) {
  const std::string q = "mixtures.action.blocks.1.self_attn.q";
  const ModelGraphs plain = build_fastwam(c, {});
  FastWamOptions options;
  options.lora[q] = LoraSpec{4, 0.5, false};
  const ModelGraphs adapted = build_fastwam(c, options);
  EXPECT_EQ(minus(node_names(adapted.step), node_names(plain.step)),
            (std::set<std::string>{q + ":lora_down", q + ":lora_up", q + ":lora_scale", q + ":lora_add"}));
  EXPECT_TRUE(minus(node_names(plain.step), node_names(adapted.step)).empty());
  EXPECT_EQ(adapted.step.nodes().size(), plain.step.nodes().size() + 4);
  EXPECT_EQ(minus(weight_names(adapted.step), weight_names(plain.step)),
            (std::set<std::string>{lora_down_name(q), lora_up_name(q)}));
  const Graph& s = adapted.step;
  EXPECT_EQ(s.value(s.find(lora_down_name(q))).shape, (Shape{4, c.action.hidden_dim}));
  EXPECT_EQ(s.value(s.find(lora_up_name(q))).shape, (Shape{c.action.attn_dim(), 4}));
  // The scale is the Affine's alpha, and the add consumes the base projection and the scaled side path.
  for (const Node& n : s.nodes()) {
    if (n.name == q + ":lora_scale") {
      EXPECT_EQ(n.op, Op::Affine);
      EXPECT_EQ(n.attrs.scalar("alpha"), 0.5);
      EXPECT_EQ(n.attrs.scalar("beta"), 0.0);
    }
    if (n.name == q + ":lora_add") {
      EXPECT_EQ(n.op, Op::Add);
      ASSERT_EQ(n.inputs.size(), 2u);
      EXPECT_EQ(s.value(n.inputs[0]).name, q + ":out");
      EXPECT_EQ(s.value(n.inputs[1]).name, q + ":lora_scale");
    }
    if (n.name == q + ":lora_up") {
      EXPECT_EQ(n.inputs.size(), 2u);  // no bias delta
    }
  }
  // The prologue and scheduler do not contain this projection.
  EXPECT_EQ(adapted.prologue.nodes().size(), plain.prologue.nodes().size());
  EXPECT_EQ(adapted.scheduler.nodes().size(), plain.scheduler.nodes().size());
}

TEST_F(FastWamTiny, LoraWithBiasDelta) {
  const std::string k = "mixtures.action.blocks.0.cross_attn.k";
  const std::string v = "mixtures.video.blocks.1.self_attn.v";  // the builder places adapters anywhere asked
  FastWamOptions options;
  options.lora[k] = LoraSpec{2, 1.0, true};
  options.lora[v] = LoraSpec{3, 2.0, true};
  const ModelGraphs plain = build_fastwam(c, {});
  const ModelGraphs adapted = build_fastwam(c, options);
  EXPECT_EQ(minus(weight_names(adapted.step), weight_names(plain.step)),
            (std::set<std::string>{lora_down_name(k), lora_up_name(k), lora_bias_name(k)}));
  EXPECT_EQ(minus(weight_names(adapted.prologue), weight_names(plain.prologue)),
            (std::set<std::string>{lora_down_name(v), lora_up_name(v), lora_bias_name(v)}));
  EXPECT_EQ(adapted.step.nodes().size(), plain.step.nodes().size() + 4);
  EXPECT_EQ(adapted.prologue.nodes().size(), plain.prologue.nodes().size() + 4);
  EXPECT_EQ(adapted.step.value(adapted.step.find(lora_bias_name(k))).shape, (Shape{c.action.attn_dim()}));
  for (const Graph* g : {&adapted.step, &adapted.prologue})
    for (const Node& n : g->nodes()) {
      if (n.name == k + ":lora_up" || n.name == v + ":lora_up") {
        EXPECT_EQ(n.inputs.size(), 3u) << n.name;
      }
    }
}

TEST_F(FastWamTiny, TeacherHasNoIntervalBranch) {
  FastWamOptions teacher;
  teacher.interval = false;
  const ModelGraphs t = build_fastwam(c, teacher);
  const ModelGraphs s = build_fastwam(c, {});
  for (const std::string& w : weight_names(t.step)) EXPECT_EQ(w.find("interval_embedding"), std::string::npos) << w;
  for (const Node& n : t.step.nodes()) EXPECT_EQ(n.name.find("interval"), std::string::npos) << n.name;
  const std::set<std::string> extra = minus(weight_names(s.step), weight_names(t.step));
  EXPECT_EQ(extra.size(), 4u);  // interval_embedding.{0,2}.{weight,bias}
  for (const std::string& w : extra) EXPECT_TRUE(starts_with(w, "mixtures.action.interval_embedding.")) << w;
  // Same interface as the student.
  EXPECT_EQ(input_names(t.step), input_names(s.step));
  EXPECT_EQ(output_names(t.step), output_names(s.step));
  EXPECT_EQ(weight_names(t.prologue), weight_names(s.prologue));
}

TEST(FastWam, RejectsOtherFamilies) {
  ModelConfig c = preset_config("tiny");
  c.family = "motus";
  try {
    build_fastwam(c, {});
    FAIL() << "did not throw";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find("motus"), std::string::npos) << e.what();
  }
}

TEST(FastWam, EveryPresetBuilds) {
  for (const std::string& preset : synth_presets()) {
    SCOPED_TRACE(preset);
    const ModelGraphs g = build_fastwam(preset_config(preset), {});  // cheap: graphs hold no weight data
    EXPECT_EQ(g.step.outputs().size(), 2u);
  }
}

// The real ActionDiT of FastWAM has about 1.0e9 parameters; the base preset uses its exact dimensions. All of
// them but the text embedding (5e6, in the prologue) are in the step graph.
TEST(FastWam, BaseActionExpertIsAboutOneBillionParameters) {
  const ModelGraphs g = build_fastwam(preset_config("base"), {});
  int64_t action = 0;
  for (ValueId id : g.step.weights()) {
    const Value& v = g.step.value(id);
    if (starts_with(v.name, "mixtures.action.") && v.name.find("interval_embedding") == std::string::npos) action += numel(v.shape);
  }
  EXPECT_GE(action, int64_t(0.95e9)) << action;
  EXPECT_LE(action, int64_t(1.1e9)) << action;
}

}  // namespace
}  // namespace wam
