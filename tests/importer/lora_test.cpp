#include "importer/lora.h"

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <unistd.h>

#include <cmath>
#include <fstream>
#include <limits>
#include <string>
#include <utility>
#include <vector>

#include "base/error.h"
#include "importer/name_map.h"
#include "importer/safetensors.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using testing::AllOf;
using testing::HasSubstr;
using testing::Not;

using Tensors = std::vector<std::pair<std::string, Tensor>>;

const std::string kQ = "mixtures.action.blocks.0.self_attn.q";       // [6, 4]
const std::string kFfn = "mixtures.action.blocks.0.ffn.0";           // [8, 4]
const std::string kO = "mixtures.action.blocks.0.cross_attn.o";      // [4, 6]
const std::string kSaved = "mixtures.action.interval_embedding.0.weight";  // [4, 3]

AdapterTargets fake_targets() {
  AdapterTargets t;
  t.projections = {{kQ, {6, 4}}, {kFfn, {8, 4}}, {kO, {4, 6}}};
  t.saved = {{kSaved, {4, 3}}};
  return t;
}

// A distinct, recognisable value pattern per tensor.
Tensor ramp(Shape shape, float start = 0.f) {
  std::vector<float> values(size_t(numel(shape)));
  for (size_t i = 0; i < values.size(); ++i) values[i] = start + 0.25f * float(i);
  return Tensor::from_f32(std::move(shape), values);
}

Tensor scalar(float value, Shape shape = {}) {
  Tensor t = Tensor::zeros(DType::F32, std::move(shape));
  t.mutable_data_as<float>()[0] = value;
  return t;
}

// The down/up pair of one projection, base weight [out, in], under `prefix` + `module` + the suffixes.
void add_pair(Tensors& out, const std::string& prefix, const std::string& module, const std::string& down_suffix,
              const std::string& up_suffix, int64_t r, int64_t out_dim, int64_t in_dim) {
  out.emplace_back(prefix + module + down_suffix, ramp({r, in_dim}, 1.f));
  out.emplace_back(prefix + module + up_suffix, ramp({out_dim, r}, -1.f));
}

void add_peft(Tensors& out, const std::string& module, int64_t r, int64_t out_dim, int64_t in_dim) {
  add_pair(out, "base_model.model.", module, ".lora_A.weight", ".lora_B.weight", r, out_dim, in_dim);
}

void add_comfy(Tensors& out, const std::string& module, int64_t r, int64_t out_dim, int64_t in_dim) {
  add_pair(out, "diffusion_model.", module, ".lora_down.weight", ".lora_up.weight", r, out_dim, in_dim);
}

// The three fake projections in PEFT naming at rank r.
Tensors peft_all(int64_t r) {
  Tensors t;
  add_peft(t, kQ, r, 6, 4);
  add_peft(t, kFfn, r, 8, 4);
  add_peft(t, kO, r, 4, 6);
  return t;
}

std::string peft_config(int64_t r, double alpha, const std::string& extra = "",
                        const std::string& targets = R"(["self_attn.q", "ffn.0", "cross_attn.o"])") {
  return std::string(R"({"peft_type": "LORA", "r": )") + std::to_string(r) + R"(, "lora_alpha": )" +
         std::to_string(alpha) + R"(, "target_modules": )" + targets +
         R"(, "bias": "none", "lora_dropout": 0.0, "task_type": null, "base_model_name_or_path": "fastwam",
            "modules_to_save": ["interval_embedding"], "rank_pattern": {}, "alpha_pattern": {},
            "use_dora": false, "layers_to_transform": null)" +
         extra + "}";
}

std::vector<std::string> projections_of(const Adapter& a) {
  std::vector<std::string> out;
  for (const LoraAdapter& l : a.lora) out.push_back(l.projection);
  return out;
}

class LoraTest : public testing::Test {
 protected:
  void SetUp() override {
    const auto* info = testing::UnitTest::GetInstance()->current_test_info();
    dir_ = fs::temp_directory_path() / ("wam_lora_" + std::to_string(::getpid()) + "_" + info->name());
    fs::remove_all(dir_);
    fs::create_directories(dir_);
  }
  void TearDown() override { fs::remove_all(dir_); }

  void write(const Tensors& tensors, const std::string& config = "") {
    write_safetensors(dir_ / "adapter_model.safetensors", tensors);
    if (!config.empty()) std::ofstream(dir_ / "adapter_config.json") << config;
  }
  Adapter read() { return read_adapter(dir_, fake_targets(), fastwam_canonical_name); }
  std::string read_error() {
    try {
      read();
    } catch (const Error& e) {
      return e.what();
    }
    ADD_FAILURE() << "read_adapter did not throw";
    return "";
  }

  fs::path dir_;
};

const std::vector<std::string> kSorted = {kO, kFfn, kQ};  // std::map order of the three projections

TEST_F(LoraTest, PeftNamingScalesAlphaOverRAndReturnsSavedModule) {
  Tensors t = peft_all(2);
  t.emplace_back("base_model.model." + kSaved, ramp({4, 3}));
  write(t, peft_config(2, 8));
  const Adapter a = read();
  EXPECT_EQ(a.naming, "peft");
  EXPECT_EQ(a.config.r, 2);
  EXPECT_EQ(a.config.lora_alpha, 8);
  ASSERT_EQ(projections_of(a), kSorted);
  for (const LoraAdapter& l : a.lora) {
    EXPECT_DOUBLE_EQ(l.scale, 4.0) << l.projection;
    EXPECT_EQ(l.rank(), 2);
    EXPECT_FALSE(l.bias_delta.defined());
    EXPECT_FALSE(l.down.writable()) << "tensors must stay borrowed views of the mapping";
  }
  const LoraAdapter& q = a.lora[2];
  EXPECT_EQ(q.down.shape(), (Shape{2, 4}));
  EXPECT_EQ(q.up.shape(), (Shape{6, 2}));
  EXPECT_EQ(q.down.to_f32()[1], 1.25f);
  EXPECT_EQ(q.up.to_f32()[1], -0.75f);
  ASSERT_EQ(a.saved.size(), 1u);
  ASSERT_TRUE(a.saved.count(kSaved));
  EXPECT_EQ(a.saved.at(kSaved).shape(), (Shape{4, 3}));
  EXPECT_EQ(a.saved.at(kSaved).to_f32()[2], 0.5f);
}

TEST_F(LoraTest, RsLoraScalesAlphaOverSqrtR) {
  write(peft_all(4), peft_config(4, 6, R"(, "use_rslora": true)"));
  const Adapter a = read();
  EXPECT_TRUE(a.config.use_rslora);
  for (const LoraAdapter& l : a.lora) EXPECT_DOUBLE_EQ(l.scale, 3.0);
}

TEST_F(LoraTest, PeftLoraBBiasIsBiasDelta) {
  Tensors t = peft_all(2);
  t.emplace_back("base_model.model." + kQ + ".lora_B.bias", ramp({6}));
  write(t, peft_config(2, 2));
  const Adapter a = read();
  EXPECT_TRUE(a.lora[2].bias_delta.defined());
  EXPECT_EQ(a.lora[2].bias_delta.shape(), (Shape{6}));
  EXPECT_FALSE(a.lora[0].bias_delta.defined());
}

TEST_F(LoraTest, DiffusersNamesResolveToCanonicalProjections) {
  Tensors t;
  const std::string p = "transformer.mixtures.action.blocks.0.";
  add_pair(t, p, "attn1.to_q", ".lora_A.weight", ".lora_B.weight", 2, 6, 4);
  add_pair(t, p, "ffn.net.0.proj", ".lora_A.weight", ".lora_B.weight", 2, 8, 4);
  add_pair(t, p, "attn2.to_out.0", ".lora_A.weight", ".lora_B.weight", 2, 4, 6);
  // Trained on diffusers names, target_modules name them too.
  write(t, peft_config(2, 4, "", R"(["to_q", "ffn.net.0.proj", "attn2.to_out.0"])"));
  const Adapter a = read();
  EXPECT_EQ(a.naming, "diffusers");
  EXPECT_EQ(projections_of(a), kSorted);
  for (const LoraAdapter& l : a.lora) EXPECT_DOUBLE_EQ(l.scale, 2.0);
}

TEST_F(LoraTest, ComfyUiPerModuleAlphaAndDiffB) {
  Tensors t;
  add_comfy(t, kQ, 2, 6, 4);
  add_comfy(t, kFfn, 4, 8, 4);
  add_comfy(t, kO, 2, 4, 6);
  t.emplace_back("diffusion_model." + kQ + ".alpha", scalar(1.0f));
  t.emplace_back("diffusion_model." + kFfn + ".alpha", scalar(2.0f, {1}));
  t.emplace_back("diffusion_model." + kQ + ".diff_b", ramp({6}, 3.f));
  write(t);  // no adapter_config.json
  const Adapter a = read();
  EXPECT_EQ(a.naming, "comfyui");
  ASSERT_EQ(projections_of(a), kSorted);
  EXPECT_DOUBLE_EQ(a.lora[2].scale, 0.5);  // q: alpha 1 / r 2
  EXPECT_DOUBLE_EQ(a.lora[1].scale, 0.5);  // ffn: alpha 2 / r 4
  EXPECT_DOUBLE_EQ(a.lora[0].scale, 1.0);  // o: no alpha, no config
  EXPECT_EQ(a.lora[1].rank(), 4);
  ASSERT_TRUE(a.lora[2].bias_delta.defined());
  EXPECT_EQ(a.lora[2].bias_delta.to_f32()[0], 3.f);
  EXPECT_FALSE(a.lora[0].bias_delta.defined());
}

TEST_F(LoraTest, ComfyUiAlphaOverridesConfigAlpha) {
  Tensors t;
  add_comfy(t, kQ, 2, 6, 4);
  add_comfy(t, kO, 2, 4, 6);
  t.emplace_back("diffusion_model." + kQ + ".alpha", scalar(1.0f));
  write(t, peft_config(2, 8));
  const Adapter a = read();
  EXPECT_DOUBLE_EQ(a.lora[1].scale, 0.5);  // q: its own alpha
  EXPECT_DOUBLE_EQ(a.lora[0].scale, 4.0);  // o: lora_alpha / r
}

TEST_F(LoraTest, KohyaUnderscorePathsResolveThroughSelfAttn) {
  Tensors t;
  const std::string p = "lora_unet_mixtures_action_blocks_0_";
  add_pair(t, p, "self_attn_q", ".lora_down.weight", ".lora_up.weight", 2, 6, 4);
  add_pair(t, p, "ffn_0", ".lora_down.weight", ".lora_up.weight", 2, 8, 4);
  add_pair(t, p, "cross_attn_o", ".lora_down.weight", ".lora_up.weight", 2, 4, 6);
  t.emplace_back(p + "self_attn_q.alpha", scalar(4.0f));
  t.emplace_back(p + "cross_attn_o.alpha", scalar(1.0f, {1}));
  write(t);
  const Adapter a = read();
  EXPECT_EQ(a.naming, "kohya");
  ASSERT_EQ(projections_of(a), kSorted);
  EXPECT_DOUBLE_EQ(a.lora[2].scale, 2.0);
  EXPECT_DOUBLE_EQ(a.lora[0].scale, 0.5);
  EXPECT_DOUBLE_EQ(a.lora[1].scale, 1.0);
}

TEST_F(LoraTest, KohyaAmbiguousPathIsRejected) {
  AdapterTargets targets;
  targets.projections = {{"a.b_c", {2, 2}}, {"a_b.c", {2, 2}}};
  Tensors t;
  add_pair(t, "lora_unet_", "a_b_c", ".lora_down.weight", ".lora_up.weight", 1, 2, 2);
  write(t);
  try {
    read_adapter(dir_, targets, fastwam_canonical_name);
    FAIL() << "expected an ambiguity error";
  } catch (const Error& e) {
    EXPECT_THAT(e.what(), AllOf(HasSubstr("ambiguous"), HasSubstr("\"a.b_c\""), HasSubstr("\"a_b.c\"")));
  }
}

TEST_F(LoraTest, AllNamingsResolveToTheSameProjections) {
  struct Case {
    std::string prefix, down, up;
    std::vector<std::string> modules;
  };
  const std::vector<Case> cases = {
      {"base_model.model.", ".lora_A.weight", ".lora_B.weight", {kQ, kFfn, kO}},
      {"transformer.mixtures.action.blocks.0.", ".lora_A.weight", ".lora_B.weight",
       {"attn1.to_q", "ffn.net.0.proj", "attn2.to_out.0"}},
      {"diffusion_model.", ".lora_down.weight", ".lora_up.weight", {kQ, kFfn, kO}},
      {"lora_unet_mixtures_action_blocks_0_", ".lora_down.weight", ".lora_up.weight",
       {"self_attn_q", "ffn_0", "cross_attn_o"}},
  };
  const int64_t dims[3][2] = {{6, 4}, {8, 4}, {4, 6}};
  for (const Case& c : cases) {
    fs::remove_all(dir_);
    fs::create_directories(dir_);
    Tensors t;
    for (size_t i = 0; i < 3; ++i) add_pair(t, c.prefix, c.modules[i], c.down, c.up, 3, dims[i][0], dims[i][1]);
    write(t, peft_config(3, 6, "", R"("all-linear")"));
    const Adapter a = read();
    EXPECT_EQ(projections_of(a), kSorted) << c.prefix;
    for (const LoraAdapter& l : a.lora) EXPECT_DOUBLE_EQ(l.scale, 2.0) << c.prefix;
  }
}

TEST_F(LoraTest, UnmatchedKeysAreAllListed) {
  Tensors t = peft_all(2);
  t.emplace_back("base_model.model.mixtures.action.blocks.7.self_attn.q.lora_A.weight", ramp({2, 4}));
  t.emplace_back("base_model.model." + kQ + ".lora_magnitude_vector", ramp({6}));
  t.emplace_back("something_else", ramp({1}));
  write(t, peft_config(2, 2));
  EXPECT_THAT(read_error(),
              AllOf(HasSubstr("adapter_model.safetensors"), HasSubstr("3 keys match no base projection"),
                    HasSubstr("\"base_model.model.mixtures.action.blocks.7.self_attn.q.lora_A.weight\""),
                    HasSubstr("\"base_model.model.mixtures.action.blocks.0.self_attn.q.lora_magnitude_vector\""),
                    HasSubstr("\"something_else\"")));
}

TEST_F(LoraTest, ManyUnmatchedKeysAreTruncated) {
  Tensors t = peft_all(2);
  for (int i = 0; i < 25; ++i) t.emplace_back("base_model.model.extra" + std::to_string(100 + i), ramp({1}));
  write(t, peft_config(2, 2));
  const std::string error = read_error();
  EXPECT_THAT(error, AllOf(HasSubstr("25 keys"), HasSubstr("extra119"), Not(HasSubstr("extra120")),
                           HasSubstr("... and 5 more")));
}

TEST_F(LoraTest, MissingLoraBIsRejected) {
  Tensors t;
  t.emplace_back("base_model.model." + kQ + ".lora_A.weight", ramp({2, 4}));
  write(t, peft_config(2, 2));
  EXPECT_THAT(read_error(), AllOf(HasSubstr("has no up (B)"), HasSubstr("\"" + kQ + "\""),
                                  HasSubstr("base_model.model." + kQ + ".lora_B.weight")));
}

TEST_F(LoraTest, RankMismatchBetweenDownAndUpIsRejected) {
  Tensors t;
  t.emplace_back("base_model.model." + kQ + ".lora_A.weight", ramp({2, 4}));
  t.emplace_back("base_model.model." + kQ + ".lora_B.weight", ramp({6, 3}));
  write(t, peft_config(2, 2));
  EXPECT_THAT(read_error(), AllOf(HasSubstr(kQ + ".lora_B.weight"), HasSubstr("expected shape [6, 2]"),
                                  HasSubstr("got [6, 3]")));
}

TEST_F(LoraTest, RankDifferentFromConfigIsRejected) {
  write(peft_all(4), peft_config(2, 2));
  EXPECT_THAT(read_error(), AllOf(HasSubstr("lora_A.weight"), HasSubstr("rank 4 differs from r = 2"),
                                  HasSubstr("adapter_config.json")));
}

TEST_F(LoraTest, WrongInShapeIsRejected) {
  Tensors t;
  add_peft(t, kQ, 2, 6, 5);  // base q is [6, 4]
  write(t, peft_config(2, 2));
  EXPECT_THAT(read_error(), AllOf(HasSubstr(kQ + ".lora_A.weight"), HasSubstr("expected shape [r, 4]"),
                                  HasSubstr("got [2, 5]"), HasSubstr("[6, 4]")));
}

TEST_F(LoraTest, WrongOutShapeIsRejected) {
  Tensors t;
  add_peft(t, kO, 2, 6, 6);  // base o is [4, 6]
  write(t, peft_config(2, 2));
  EXPECT_THAT(read_error(), AllOf(HasSubstr(kO + ".lora_B.weight"), HasSubstr("expected shape [4, 2]"),
                                  HasSubstr("got [6, 2]")));
}

TEST_F(LoraTest, NonScalarAlphaIsRejected) {
  Tensors t;
  add_comfy(t, kQ, 2, 6, 4);
  t.emplace_back("diffusion_model." + kQ + ".alpha", ramp({2}));
  write(t);
  EXPECT_THAT(read_error(), AllOf(HasSubstr(kQ + ".alpha"), HasSubstr("expected a scalar"), HasSubstr("got [2]")));
}

TEST_F(LoraTest, NonFiniteOrIntegerAlphaIsRejected) {
  Tensors t;
  add_comfy(t, kQ, 2, 6, 4);
  t.emplace_back("diffusion_model." + kQ + ".alpha", scalar(std::numeric_limits<float>::infinity()));
  write(t);
  EXPECT_THAT(read_error(), AllOf(HasSubstr(kQ + ".alpha"), HasSubstr("expected a finite value")));

  Tensors u;
  add_comfy(u, kQ, 2, 6, 4);
  u.emplace_back("diffusion_model." + kQ + ".alpha", Tensor::zeros(DType::I64, {}));
  write(u);
  EXPECT_THAT(read_error(), AllOf(HasSubstr(kQ + ".alpha"), HasSubstr("expected a float dtype"), HasSubstr("I64")));
}

TEST_F(LoraTest, BiasDeltaOfWrongShapeIsRejected) {
  Tensors t;
  add_comfy(t, kQ, 2, 6, 4);
  t.emplace_back("diffusion_model." + kQ + ".diff_b", ramp({4}));
  write(t);
  EXPECT_THAT(read_error(), AllOf(HasSubstr(kQ + ".diff_b"), HasSubstr("expected shape [6]"), HasSubstr("got [4]")));
}

TEST_F(LoraTest, SavedTensorShapeAndModulesToSaveAreChecked) {
  Tensors t = peft_all(2);
  t.emplace_back("base_model.model." + kSaved, ramp({4, 4}));
  write(t, peft_config(2, 2));
  EXPECT_THAT(read_error(), AllOf(HasSubstr(kSaved), HasSubstr("expected shape [4, 3]"), HasSubstr("got [4, 4]")));

  Tensors u = peft_all(2);
  u.emplace_back("base_model.model." + kSaved, ramp({4, 3}));
  write(u, R"({"peft_type": "LORA", "r": 2, "lora_alpha": 2, "target_modules": ["q", "o", "0"]})");
  EXPECT_THAT(read_error(), AllOf(HasSubstr(kSaved), HasSubstr("modules_to_save")));
}

TEST_F(LoraTest, MixedNamingsAreRejected) {
  Tensors t = peft_all(2);
  add_pair(t, "lora_unet_", "mixtures_action_blocks_0_ffn_0", ".lora_down.weight", ".lora_up.weight", 2, 8, 4);
  write(t, peft_config(2, 2));
  EXPECT_THAT(read_error(), AllOf(HasSubstr("mixes adapter namings"), HasSubstr("6 keys in the peft naming"),
                                  HasSubstr("2 keys in the kohya naming"), HasSubstr("lora_unet_mixtures")));
}

TEST_F(LoraTest, TwoNamesForOneTensorAreRejected) {
  Tensors t;
  add_pair(t, "transformer.", kQ, ".lora_A.weight", ".lora_B.weight", 2, 6, 4);
  t.emplace_back("transformer.mixtures.action.blocks.0.attn1.to_q.lora_A.weight", ramp({2, 4}));
  write(t, peft_config(2, 2));
  EXPECT_THAT(read_error(), AllOf(HasSubstr("both give the down (A)"), HasSubstr("attn1.to_q.lora_A.weight")));
}

TEST_F(LoraTest, ModuleNotInTargetModulesIsRejected) {
  write(peft_all(2), peft_config(2, 2, "", R"(["self_attn.q", "ffn.0"])"));
  EXPECT_THAT(read_error(), AllOf(HasSubstr("\"" + kO + "\""), HasSubstr("not covered by target_modules"),
                                  HasSubstr(R"(["self_attn.q","ffn.0"])")));
  // A suffix must match whole path components: "attn.o" does not cover "cross_attn.o".
  write(peft_all(2), peft_config(2, 2, "", R"(["self_attn.q", "ffn.0", "attn.o"])"));
  EXPECT_THAT(read_error(), HasSubstr("not covered by target_modules"));
}

TEST_F(LoraTest, TargetModulesRegexStringMustMatchWholePath) {
  write(peft_all(2),
        peft_config(2, 2, "", R"j("mixtures\\.action\\.blocks\\.\\d+\\.(self_attn\\.q|ffn\\.0|cross_attn\\.o)")j"));
  const Adapter a = read();
  EXPECT_EQ(a.lora.size(), 3u);
  ASSERT_EQ(a.config.target_modules.size(), 1u);
  // re.fullmatch semantics: a pattern matching only part of the path does not cover it.
  write(peft_all(2), peft_config(2, 2, "", R"("self_attn\\.q|ffn\\.0|cross_attn\\.o")"));
  EXPECT_THAT(read_error(), HasSubstr("not covered by target_modules"));
}

TEST_F(LoraTest, PeftNamingRequiresConfig) {
  write(peft_all(2));
  EXPECT_THAT(read_error(), AllOf(HasSubstr("adapter_config.json"), HasSubstr("missing")));
}

TEST_F(LoraTest, ConfigFieldErrorsNameTheField) {
  const std::string label = "adapter/adapter_config.json";
  auto error = [&](const std::string& text) {
    try {
      parse_adapter_config(text, label);
    } catch (const Error& e) {
      return std::string(e.what());
    }
    return std::string("no error");
  };
  const std::string tm = R"(, "target_modules": ["q"])";
  EXPECT_EQ(error(R"({"peft_type": "LORA", "r": -3, "lora_alpha": 8)" + tm + "}"),
            "adapter/adapter_config.json: r: expected a positive integer, got -3");
  EXPECT_EQ(error(R"({"peft_type": "LORA", "r": "4", "lora_alpha": 8)" + tm + "}"),
            "adapter/adapter_config.json: r: expected a positive integer, got \"4\"");
  EXPECT_EQ(error(R"({"peft_type": "LORA", "r": 2.5, "lora_alpha": 8)" + tm + "}"),
            "adapter/adapter_config.json: r: expected a positive integer, got 2.5");
  EXPECT_THAT(error(R"({"peft_type": "IA3", "r": 4, "lora_alpha": 8)" + tm + "}"),
              AllOf(HasSubstr(label + ": peft_type: expected \"LORA\""), HasSubstr("got \"IA3\"")));
  EXPECT_EQ(error(R"({"peft_type": "LORA", "r": 4)" + tm + "}"), label + ": lora_alpha: missing");
  EXPECT_EQ(error(R"({"peft_type": "LORA", "r": 4, "lora_alpha": 0)" + tm + "}"),
            label + ": lora_alpha: expected a positive number, got 0");
  EXPECT_EQ(error(R"({"peft_type": "LORA", "r": 4, "lora_alpha": 8, "use_rslora": "yes")" + tm + "}"),
            label + ": use_rslora: expected true or false, got \"yes\"");
  EXPECT_EQ(error(R"({"peft_type": "LORA", "r": 4, "lora_alpha": 8, "target_modules": 3})"),
            label + ": target_modules: expected a list of strings or a string, got 3");
  EXPECT_EQ(error(R"({"peft_type": "LORA", "r": 4, "lora_alpha": 8, "target_modules": ["q", 1]})"),
            label + ": target_modules[1]: expected a non-empty string, got 1");
  EXPECT_THAT(error(R"({"peft_type": "LORA", "r": 4, "lora_alpha": 8, "target_modules": "(q"})"),
              HasSubstr(label + ": target_modules: invalid regular expression"));
  EXPECT_EQ(error(R"({"peft_type": "LORA", "r": 4, "lora_alpha": 8, "modules_to_save": "x")" + tm + "}"),
            label + ": modules_to_save: expected a list of strings, got \"x\"");
  EXPECT_THAT(error(R"({"peft_type": "LORA", "r": 4, "lora_alpha": 8, "rank_pattern": {"q": 8})" + tm + "}"),
              AllOf(HasSubstr(label + ": rank_pattern: per-module ranks"), HasSubstr("not supported")));
  EXPECT_THAT(error(R"({"peft_type": "LORA", "r": 4, "lora_alpha": 8, "alpha_pattern": {"q": 8})" + tm + "}"),
              AllOf(HasSubstr(label + ": alpha_pattern"), HasSubstr("not supported")));
  EXPECT_THAT(error(R"({"peft_type": "LORA", "r": 4, "lora_alpha": 8, "use_dora": true)" + tm + "}"),
              HasSubstr(label + ": use_dora: DoRA"));
  EXPECT_THAT(error("[1, 2]"), HasSubstr(label + ": expected a JSON object"));
  EXPECT_THAT(error("{"), HasSubstr(label + ": not valid JSON"));
}

TEST_F(LoraTest, ConfigDefaultsAndUnknownFields) {
  const AdapterConfig c = parse_adapter_config(peft_config(16, 32), "adapter_config.json");
  EXPECT_EQ(c.peft_type, "LORA");
  EXPECT_EQ(c.r, 16);
  EXPECT_DOUBLE_EQ(c.lora_alpha, 32);
  EXPECT_FALSE(c.use_rslora);
  EXPECT_EQ(c.target_modules, (std::vector<std::string>{"self_attn.q", "ffn.0", "cross_attn.o"}));
  EXPECT_EQ(c.modules_to_save, (std::vector<std::string>{"interval_embedding"}));
  const AdapterConfig s = parse_adapter_config(
      R"({"peft_type": "LORA", "r": 4, "lora_alpha": 4.5, "target_modules": "all-linear", "modules_to_save": null})",
      "adapter_config.json");
  EXPECT_EQ(s.target_modules, (std::vector<std::string>{"all-linear"}));
  EXPECT_TRUE(s.modules_to_save.empty());
  EXPECT_DOUBLE_EQ(s.lora_alpha, 4.5);
}

TEST_F(LoraTest, EmptyOrUnknownNamingFileIsRejected) {
  write({}, peft_config(2, 2));
  EXPECT_THAT(read_error(), HasSubstr("holds no tensors"));
  write({{"weird.key", ramp({1})}}, peft_config(2, 2));
  EXPECT_THAT(read_error(), AllOf(HasSubstr("no key uses a known adapter naming"), HasSubstr("\"weird.key\"")));
}

}  // namespace
}  // namespace wam
