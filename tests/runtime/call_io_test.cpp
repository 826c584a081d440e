// The tensors of one policy call (docs/run-io.md): completing and validating the inputs, and the state /
// action normalization.
#include <gtest/gtest.h>

#include <cmath>
#include <functional>
#include <string>
#include <vector>

#include "base/error.h"
#include "tests/test_util.h"
#include "importer/synth.h"
#include "runtime/call_io.h"

namespace wam {
namespace {

using testing::throws_with;

std::vector<uint8_t> bytes(const Tensor& t) {
  const uint8_t* p = t.data_as<uint8_t>();
  return std::vector<uint8_t>(p, p + t.numel());
}

Tensor filled(Shape shape, float value) { return Tensor::from_f32(shape, std::vector<float>(size_t(numel(shape)), value)); }

class CallInputsTest : public ::testing::Test {
 protected:
  const ModelConfig c = preset_config("tiny");
  Shape noise_shape() const { return {c.action.horizon, c.action.action_dim}; }
  Shape text_shape() const { return {c.text_len, c.action.text_dim}; }
  Shape state_shape() const { return {c.proprio_dim}; }
  Shape latent_shape() const { return {c.video.in_dim, 1, c.latent_h, c.latent_w}; }
  TensorMap all_given() const {
    return {{"noise", filled(noise_shape(), 0.5f)}, {"text", filled(text_shape(), -1.0f)}, {"state", filled(state_shape(), 2.0f)},
            {"obs_latent", filled(latent_shape(), 0.25f)}};
  }
};

TEST_F(CallInputsTest, GeneratesEveryMissingInput) {
  TensorMap generated;
  const CallInputs in = complete_inputs(c, {}, 7, generated);
  EXPECT_EQ(in.noise.shape(), noise_shape());
  EXPECT_EQ(in.text.shape(), text_shape());
  EXPECT_EQ(in.state.shape(), state_shape());
  EXPECT_EQ(in.obs_latent.shape(), latent_shape());
  for (const Tensor* t : {&in.noise, &in.text, &in.state, &in.obs_latent}) EXPECT_EQ(t->dtype(), DType::F32);
  // The generated ones are reported (text_mask is not generated: its default is all ones).
  std::vector<std::string> names;
  for (const auto& [name, t] : generated) names.push_back(name);
  EXPECT_EQ(names, (std::vector<std::string>{"noise", "obs_latent", "state", "text"}));
  EXPECT_EQ(generated.at("noise").to_f32(), in.noise.to_f32());
  EXPECT_EQ(generated.at("obs_latent").to_f32(), in.obs_latent.to_f32());
  EXPECT_EQ(in.text_mask.dtype(), DType::U8);
  EXPECT_EQ(in.text_mask.shape(), (Shape{c.text_len}));
  EXPECT_EQ(bytes(in.text_mask), std::vector<uint8_t>(size_t(c.text_len), 1));
  // Standard normals, roughly.
  double sum = 0, sq = 0;
  const auto v = in.obs_latent.to_f32();
  for (float x : v) sum += x, sq += double(x) * x;
  EXPECT_NEAR(sum / double(v.size()), 0.0, 0.2);
  EXPECT_NEAR(sq / double(v.size()), 1.0, 0.3);
}

TEST_F(CallInputsTest, GenerationIsDeterministicPerSeed) {
  TensorMap g1, g2, g3;
  const CallInputs a = complete_inputs(c, {}, 42, g1);
  const CallInputs b = complete_inputs(c, {}, 42, g2);
  const CallInputs d = complete_inputs(c, {}, 43, g3);
  EXPECT_EQ(a.noise.to_f32(), b.noise.to_f32());
  EXPECT_EQ(a.text.to_f32(), b.text.to_f32());
  EXPECT_EQ(a.state.to_f32(), b.state.to_f32());
  EXPECT_EQ(a.obs_latent.to_f32(), b.obs_latent.to_f32());
  EXPECT_NE(a.noise.to_f32(), d.noise.to_f32());
  EXPECT_NE(a.text.to_f32(), d.text.to_f32());
  EXPECT_NE(a.state.to_f32(), d.state.to_f32());
  EXPECT_NE(a.obs_latent.to_f32(), d.obs_latent.to_f32());
  // A tensor's values do not depend on which others are given.
  TensorMap g4;
  TensorMap given = {{"text", filled(text_shape(), 0.0f)}};
  const CallInputs e = complete_inputs(c, given, 42, g4);
  EXPECT_EQ(e.noise.to_f32(), a.noise.to_f32());
  EXPECT_FALSE(g4.count("text"));
  EXPECT_EQ(g4.size(), 3u);
}

TEST_F(CallInputsTest, GivenInputsPassThrough) {
  TensorMap generated;
  const CallInputs in = complete_inputs(c, all_given(), 0, generated);
  EXPECT_TRUE(generated.empty());
  EXPECT_EQ(in.noise.to_f32(), filled(noise_shape(), 0.5f).to_f32());
  EXPECT_EQ(in.state.to_f32(), filled(state_shape(), 2.0f).to_f32());
  EXPECT_EQ(in.obs_latent.to_f32(), filled(latent_shape(), 0.25f).to_f32());
}

TEST_F(CallInputsTest, RejectsUnknownNames) {
  TensorMap given = all_given(), generated;
  given["noize"] = filled(noise_shape(), 0.0f);
  EXPECT_TRUE(throws_with([&] { complete_inputs(c, given, 0, generated); }, {"'noize'", "not an input"}));
}

TEST_F(CallInputsTest, RejectsWrongDtype) {
  for (const std::string name : {"noise", "text", "state", "obs_latent"}) {
    TensorMap given = all_given(), generated;
    given[name] = Tensor::zeros(DType::U8, given[name].shape());
    EXPECT_TRUE(throws_with([&] { complete_inputs(c, given, 0, generated); }, {"'" + name + "'", "F32", "U8"})) << name;
    given[name] = Tensor::zeros(DType::F64, given[name].shape());
    EXPECT_TRUE(throws_with([&] { complete_inputs(c, given, 0, generated); }, {"'" + name + "'", "F64"})) << name;
  }
  TensorMap given = all_given(), generated;
  given["text_mask"] = Tensor::zeros(DType::I32, {c.text_len});
  EXPECT_TRUE(throws_with([&] { complete_inputs(c, given, 0, generated); }, {"'text_mask'", "F32 or U8", "I32"}));
}

TEST_F(CallInputsTest, RejectsWrongShape) {
  for (const std::string name : {"noise", "text", "state", "obs_latent"}) {
    TensorMap given = all_given(), generated;
    Shape shape = given[name].shape();
    shape.back() += 1;
    given[name] = filled(shape, 0.0f);
    EXPECT_TRUE(throws_with([&] { complete_inputs(c, given, 0, generated); }, {"'" + name + "'", "expected shape", shape_str(shape)})) << name;
  }
  TensorMap given = all_given(), generated;
  given["noise"] = filled({c.action.horizon * c.action.action_dim}, 0.0f);  // same count, wrong rank
  EXPECT_TRUE(throws_with([&] { complete_inputs(c, given, 0, generated); }, {"'noise'", shape_str(noise_shape())}));
  given = all_given();
  given["text_mask"] = Tensor::zeros(DType::U8, {c.text_len + 1});
  EXPECT_TRUE(throws_with([&] { complete_inputs(c, given, 0, generated); }, {"'text_mask'", "expected shape"}));
}

TEST_F(CallInputsTest, TextMaskAcceptsF32AndU8) {
  std::vector<float> fmask(size_t(c.text_len), 0.0f);
  fmask[0] = 1.0f, fmask[2] = 0.5f, fmask[3] = -2.0f;
  Tensor umask = Tensor::zeros(DType::U8, {c.text_len});
  umask.mutable_data_as<uint8_t>()[0] = 1, umask.mutable_data_as<uint8_t>()[2] = 255, umask.mutable_data_as<uint8_t>()[3] = 7;
  std::vector<uint8_t> expected(size_t(c.text_len), 0);
  expected[0] = expected[2] = expected[3] = 1;  // nonzero = valid, normalized to 1
  for (const Tensor& mask : {Tensor::from_f32({c.text_len}, fmask), umask}) {
    TensorMap given = all_given(), generated;
    given["text_mask"] = mask;
    const CallInputs in = complete_inputs(c, given, 0, generated);
    EXPECT_EQ(in.text_mask.dtype(), DType::U8);
    EXPECT_EQ(bytes(in.text_mask), expected) << dtype_name(mask.dtype());
    EXPECT_TRUE(generated.empty());
  }
}

// ---- normalization ----

TEST(Normalization, StateIsZScoredWithEpsilonAndClamped) {
  const std::vector<double> mean = {1.0, -2.0, 0.0, 0.5, 3.0}, std = {2.0, 0.5, 1e-8, 1.0, 0.0};
  const std::vector<float> state = {5.0f, -2.25f, float(1e-8), 100.0f, 2.0f};
  const std::vector<float> out = normalize_state(state, mean, std);
  ASSERT_EQ(out.size(), state.size());
  EXPECT_FLOAT_EQ(out[0], float(4.0 / (2.0 + 1e-8)));
  EXPECT_FLOAT_EQ(out[1], float(-0.25 / (0.5 + 1e-8)));
  EXPECT_NEAR(out[2], 0.5, 1e-6);  // 1e-8 / (1e-8 + 1e-8): the epsilon is added to std
  EXPECT_EQ(out[3], 5.0f);         // clamped
  EXPECT_EQ(out[4], -5.0f);        // std 0: -1 / 1e-8, clamped
  EXPECT_EQ(normalize_state({-1e30f}, {0.0}, {1.0})[0], -5.0f);
  EXPECT_EQ(normalize_state({4.999f}, {0.0}, {1.0})[0], 4.999f);
}

TEST(Normalization, DenormalizeActionInvertsPerColumn) {
  const int64_t A = 3, H = 4;
  const std::vector<double> mean = {0.5, -1.0, 10.0}, std = {2.0, 0.25, 3.0};
  std::vector<float> action(size_t(H * A));
  for (size_t i = 0; i < action.size(); ++i) action[i] = float(std::sin(double(i)) * 2.0);
  std::vector<float> robot(action.size());
  denormalize_action(action.data(), action.size(), mean, std, robot.data());
  for (int64_t h = 0; h < H; ++h)
    for (int64_t a = 0; a < A; ++a) {
      const size_t i = size_t(h * A + a);
      EXPECT_FLOAT_EQ(robot[i], float(double(action[i]) * (std[a] + 1e-8) + mean[a])) << h << "," << a;
    }
  // Normalizing the robot-unit action with the same statistics gives the normalized action back.
  for (int64_t h = 0; h < H; ++h) {
    const std::vector<float> row(robot.begin() + h * A, robot.begin() + (h + 1) * A);
    const std::vector<float> back = normalize_state(row, mean, std);
    for (int64_t a = 0; a < A; ++a) EXPECT_NEAR(back[a], action[size_t(h * A + a)], 1e-5) << h << "," << a;
  }
}

}  // namespace
}  // namespace wam
