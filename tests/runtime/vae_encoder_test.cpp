// The Wan2.2 VAE's encoder: the checkpoint's tensors checked and put in the engine's layout
// (importer/wan_vae.h), and the encoder's graph (graph/builders/wan_vae.h) run by the engine on every ISA
// against the reference executor. That the graph computes upstream's encode() is tests/reference's
// vae_end_to_end_test.py (PyTorch, upstream's module structure).
#include <gtest/gtest.h>

#include <filesystem>
#include <random>

#include "engine/arena.h"
#include "engine/plan.h"
#include "engine/reference_executor.h"
#include "graph/builders/wan_vae.h"
#include "importer/safetensors.h"
#include "importer/wan_vae.h"
#include "tests/kernels/kernel_test_util.h"
#include "tests/test_util.h"
#include "tests/wan_vae_checkpoint.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using testing::all_close;
using testing::wan_vae_checkpoint;

class VaeFiles : public ::testing::Test {
 protected:
  testing::TempDir dir;
  fs::path write(const std::vector<std::pair<std::string, Tensor>>& tensors, const std::string& name = "vae.safetensors") {
    write_safetensors(dir / name, tensors, {});
    return dir / name;
  }
  ::testing::AssertionResult refused(const std::vector<std::pair<std::string, Tensor>>& tensors, const std::vector<std::string>& parts) {
    const fs::path file = write(tensors, "bad.safetensors");
    std::vector<std::string> all = parts;
    all.push_back(file.string());
    return testing::throws_with([&] { load_wan_vae_encoder(file); }, all);
  }
};

TEST_F(VaeFiles, ReadsWidthAndLatentFromTheShapesAndKeepsOneFramesTensors) {
  const WanVaeEncoder vae = load_wan_vae_encoder(write(wan_vae_checkpoint(8, 6, 1)));
  EXPECT_EQ(vae.dim, 8);
  EXPECT_EQ(vae.z, 6);
  EXPECT_FALSE(vae.prefixed);
  EXPECT_EQ(vae.weights.size(), 82u);  // spec 1.3: the first frame uses 82 of the encoder's and conv1's 86
  EXPECT_EQ(vae.ignored, 7);            // 4 time_conv, conv2's 2, one decoder tensor
  EXPECT_EQ(vae.weights.at("vae.encoder.conv1.weight").shape(), (Shape{8, 3, 3, 12}));
  EXPECT_EQ(vae.weights.at("vae.encoder.downsamples.1.downsamples.0.shortcut.weight").shape(), (Shape{16, 8}));
  EXPECT_EQ(vae.weights.at("vae.encoder.middle.1.to_qkv.weight").shape(), (Shape{96, 32}));
  EXPECT_EQ(vae.weights.at("vae.encoder.head.0.gamma").shape(), (Shape{32}));
  EXPECT_EQ(vae.weights.at("vae.conv1.weight").shape(), (Shape{6, 12}));  // mu's rows only
  EXPECT_EQ(vae.weights.at("vae.conv1.bias").shape(), (Shape{6}));
}

TEST_F(VaeFiles, TakesTheLastTemporalTapInOhwiOrderAndPatchifysChannelOrder) {
  const auto tensors = wan_vae_checkpoint(8, 6, 2);
  const WanVaeEncoder vae = load_wan_vae_encoder(write(tensors));
  auto source = [&](const std::string& name) {
    for (const auto& [n, t] : tensors)
      if (n == name) return t.to_f32();
    return std::vector<float>{};
  };
  // residual.2 of stage 0 block 0: W[o, i, 2, y, x] -> [o, y, x, i]
  const std::vector<float> w = source("encoder.downsamples.0.downsamples.0.residual.2.weight");  // [8, 8, 3, 3, 3]
  const std::vector<float> got = vae.weights.at("vae.encoder.downsamples.0.downsamples.0.residual.2.weight").to_f32();
  for (int64_t o : {0, 7})
    for (int64_t i : {0, 5})
      EXPECT_EQ(got[size_t(((o * 3 + 1) * 3 + 2) * 8 + i)], w[size_t((((o * 8 + i) * 3 + 2) * 3 + 1) * 3 + 2)]);
  // encoder.conv1: engine channel c*4 + q*2 + r is upstream's c*4 + r*2 + q (q row, r column offset).
  const std::vector<float> first = source("encoder.conv1.weight");  // [8, 12, 3, 3, 3]
  const std::vector<float> mapped = vae.weights.at("vae.encoder.conv1.weight").to_f32();
  EXPECT_EQ(mapped[size_t(((3 * 3 + 0) * 3 + 0) * 12 + 1 * 4 + 0 * 2 + 1)], first[size_t((((3 * 12 + 1 * 4 + 1 * 2 + 0) * 3 + 2) * 3 + 0) * 3 + 0)]);
}

TEST_F(VaeFiles, ModelPrefixedNamesGiveTheSameWeights) {
  const WanVaeEncoder plain = load_wan_vae_encoder(write(wan_vae_checkpoint(8, 6, 3)));
  const WanVaeEncoder prefixed = load_wan_vae_encoder(write(wan_vae_checkpoint(8, 6, 3, "model."), "prefixed.safetensors"));
  EXPECT_TRUE(prefixed.prefixed);
  ASSERT_EQ(prefixed.weights.size(), plain.weights.size());
  for (const auto& [name, t] : plain.weights) EXPECT_EQ(prefixed.weights.at(name).to_f32(), t.to_f32()) << name;
}

TEST_F(VaeFiles, RefusesWhatIsNotTheWan22VaeNamingTheTensor) {
  auto without = [](std::vector<std::pair<std::string, Tensor>> t, const std::string& name) {
    std::erase_if(t, [&](const auto& p) { return p.first == name; });
    return t;
  };
  auto base = wan_vae_checkpoint(8, 6, 4);
  EXPECT_TRUE(refused(without(base, "encoder.middle.1.proj.bias"), {"'encoder.middle.1.proj.bias'", "missing"}));
  auto misshapen = base;
  for (auto& [n, t] : misshapen)
    if (n == "encoder.downsamples.1.downsamples.1.residual.6.weight") t = Tensor::zeros(DType::F32, {32, 32, 3, 3, 3});
  EXPECT_TRUE(refused(misshapen, {"'encoder.downsamples.1.downsamples.1.residual.6.weight'", "[32, 32, 3, 3, 3]", "expected [16, 16, 3, 3, 3]"}));
  auto unknown = base;
  unknown.emplace_back("encoder.extra.weight", Tensor::zeros(DType::F32, {2}));
  EXPECT_TRUE(refused(unknown, {"unknown tensor", "'encoder.extra.weight'"}));
  auto mixed = base;
  mixed.front().first = "model." + mixed.front().first;
  EXPECT_TRUE(refused(mixed, {"start with 'model.'", "all or none"}));
  auto integer = base;
  integer.back().second = Tensor::zeros(DType::I32, integer.back().second.shape());
  EXPECT_TRUE(refused(integer, {"'decoder.conv1.weight'", "I32", "expected a float"}));
  EXPECT_TRUE(refused(without(base, "encoder.conv1.weight"), {"'encoder.conv1.weight'", "missing", "Wan2.2_VAE"}));
}

// The encoder's graph on the engine against the reference executor, every ISA, f32 and bf16 weights, both
// canvases' aspect (a RoboTwin-like 64 x 48 and a LIBERO-like 32 x 64 at this small width).
class VaeEncoderPlan : public ::testing::TestWithParam<kernels::Isa> {};

TEST_P(VaeEncoderPlan, MatchesTheReferenceExecutor) {
  WAM_SKIP_UNSUPPORTED_ISA(GetParam());
  const testing::TempDir dir;
  write_safetensors(dir / "vae.safetensors", wan_vae_checkpoint(8, 6, 5), {});
  const WanVaeEncoder vae = load_wan_vae_encoder(dir / "vae.safetensors");
  for (const auto& [h, w] : {std::pair<int64_t, int64_t>{64, 48}, {32, 64}}) {
    const Graph g = build_wan_vae_encoder({vae.dim, vae.z, h, w, {0.1f, -0.2f, 0.3f, 0, 0.5f, -0.6f}, {0.5f, 1, 2, 0.25f, 1.5f, 0.75f}});
    const TensorMap in = {{"pixels", Tensor::from_f32({3, 1, h, w}, testing::random_floats(size_t(3 * h * w), 9))}};
    const Tensor want = run_reference(g, vae.weights, in).at("obs_latent");
    EXPECT_EQ(want.shape(), (Shape{6, 1, h / 16, w / 16}));
    for (const DType dtype : {DType::F32, DType::BF16}) {
      WeightStorePacked weights(vae.weights, dtype);
      ThreadPool pool(2);
      Arena arena;
      auto plan = Plan::build(g, weights, PlanOptions{dtype, GetParam(), 2, {}});
      const Tensor got = run_plan(*plan, in, arena, pool).at("obs_latent");
      if (dtype == DType::F32) EXPECT_TRUE(all_close(got, want, 1e-5, 1e-4)) << h << " x " << w;
      else EXPECT_TRUE(all_close(got, want, testing::kBf16Atol * 5, testing::kBf16Rtol * 5)) << "bf16 " << h << " x " << w;
      EXPECT_GT(plan->stats().flops, 0);
    }
  }
}

INSTANTIATE_TEST_SUITE_P(AllIsas, VaeEncoderPlan, ::testing::ValuesIn(testing::all_isas()), testing::isa_test_name);

TEST(VaeEncoderGraph, RefusesACanvasNotOf16PixelPatchesAndWrongStatistics) {
  EXPECT_TRUE(testing::throws_with([] { build_wan_vae_encoder({8, 6, 40, 48, std::vector<float>(6), std::vector<float>(6, 1)}); }, {"40 x 48", "multiple of 16"}));
  EXPECT_TRUE(testing::throws_with([] { build_wan_vae_encoder({8, 6, 32, 48, std::vector<float>(5), std::vector<float>(6, 1)}); }, {"5 latent means", "6 latent channels"}));
  EXPECT_TRUE(testing::throws_with([] { build_wan_vae_encoder({8, 2, 32, 48, {0, 0}, {1, 0}}); }, {"std[1]", "positive"}));
}

}  // namespace
}  // namespace wam
