// The Wan2.2 VAE's encoder: the checkpoint's tensors checked and put in the engine's layout
// (importer/wan_vae.h), and the encoder's graph (graph/builders/wan_vae.h) run by the engine on every ISA
// against the reference executor. That the graph computes upstream's encode() is tests/reference's
// vae_end_to_end_test.py (PyTorch, upstream's module structure).
#include <gtest/gtest.h>

#include <cstring>
#include <filesystem>
#include <random>

#include "engine/arena.h"
#include "engine/plan.h"
#include "engine/reference_executor.h"
#include "graph/builders/wan_vae.h"
#include "graph/passes/fusion.h"
#include "importer/safetensors.h"
#include "importer/synth.h"
#include "importer/wan_vae.h"
#include "runtime/bundle.h"
#include "runtime/canvas.h"
#include "runtime/engine_runner.h"
#include "wam/wam.h"
#include "wam/wam.hpp"
#include "tests/kernels/kernel_test_util.h"
#include "tests/test_util.h"
#include "tests/wan_vae_checkpoint.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using testing::all_close;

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
  const WanVaeEncoder vae = load_wan_vae_encoder(write(testing::wan_vae_checkpoint(8, 6, 1)));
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
  const auto tensors = testing::wan_vae_checkpoint(8, 6, 2);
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
  const WanVaeEncoder plain = load_wan_vae_encoder(write(testing::wan_vae_checkpoint(8, 6, 3)));
  const WanVaeEncoder prefixed = load_wan_vae_encoder(write(testing::wan_vae_checkpoint(8, 6, 3, "model."), "prefixed.safetensors"));
  EXPECT_TRUE(prefixed.prefixed);
  ASSERT_EQ(prefixed.weights.size(), plain.weights.size());
  for (const auto& [name, t] : plain.weights) EXPECT_EQ(prefixed.weights.at(name).to_f32(), t.to_f32()) << name;
}

TEST_F(VaeFiles, RefusesWhatIsNotTheWan22VaeNamingTheTensor) {
  auto without = [](std::vector<std::pair<std::string, Tensor>> t, const std::string& name) {
    std::erase_if(t, [&](const auto& p) { return p.first == name; });
    return t;
  };
  auto base = testing::wan_vae_checkpoint(8, 6, 4);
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
  write_safetensors(dir / "vae.safetensors", testing::wan_vae_checkpoint(8, 6, 5), {});
  const WanVaeEncoder vae = load_wan_vae_encoder(dir / "vae.safetensors");
  for (const auto& [h, w] : {std::pair<int64_t, int64_t>{64, 48}, {32, 64}}) {
    const Graph g = build_wan_vae_encoder({vae.dim, vae.z, h, w, {0.1f, -0.2f, 0.3f, 0, 0.5f, -0.6f}, {0.5f, 1, 2, 0.25f, 1.5f, 0.75f}});
    const TensorMap in = {{"pixels", Tensor::from_f32({3, 1, h, w}, testing::random_floats(size_t(3 * h * w), 9))}};
    const Tensor want = run_reference(g, vae.weights, in).at("obs_latent");
    EXPECT_EQ(want.shape(), (Shape{6, 1, h / 16, w / 16}));
    // As built, and as the compiler fuses it (RMSNormSiLU, Conv2dResidual with the skip written over in place).
    Graph fused = g;
    PassContext ctx;
    ctx.weights = &vae.weights;
    run_fusion(fused, ctx);
    for (const Graph* graph : {&g, static_cast<const Graph*>(&fused)})
      for (const DType dtype : {DType::F32, DType::BF16}) {
        WeightStorePacked weights(vae.weights, dtype);
        ThreadPool pool(2);
        Arena arena;
        auto plan = Plan::build(*graph, weights, PlanOptions{dtype, GetParam(), 2, {}});
        const Tensor got = run_plan(*plan, in, arena, pool).at("obs_latent");
        const char* which = graph == &g ? "unfused" : "fused";
        if (dtype == DType::F32) EXPECT_TRUE(all_close(got, want, 1e-5, 1e-4)) << which << " " << h << " x " << w;
        else EXPECT_TRUE(all_close(got, want, testing::kBf16Atol * 5, testing::kBf16Rtol * 5)) << which << " bf16 " << h << " x " << w;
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


// A session on a bundle with the encoder: a call on images equals the call on their latent, bit for bit, in
// the C++ API and the C ABI; what the images made comes back; bad image input is an error naming it.
class ImageCalls : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = new testing::TempDir();
    synthesize_export(*dir_ / "export", SynthOptions{});  // tiny, RoboTwin: 3 cameras, a 64 x 96 canvas
    write_safetensors(*dir_ / "vae.safetensors", testing::wan_vae_checkpoint(8, 8, 11), {});
    ConvertOptions with_vae;
    with_vae.vae = *dir_ / "vae.safetensors";
    convert_export(*dir_ / "export", *dir_ / "images.wamb", with_vae);
    convert_export(*dir_ / "export", *dir_ / "latent.wamb", {});
  }
  static void TearDownTestSuite() { delete dir_, dir_ = nullptr; }
  static testing::TempDir* dir_;

  static std::shared_ptr<const Model> load(const char* bundle, int threads) {
    ModelOptions o;
    o.threads = threads;
    return Model::load((*dir_ / bundle).string(), o);
  }
  static Inputs call(std::span<const float> noise, std::span<const float> text, std::span<const float> state,
                     std::span<const float> latent, std::span<const CameraImage> images) {
    Inputs in;
    in.noise = noise, in.text = text, in.state = state, in.obs_latent = latent, in.images = images;
    return in;
  }

  // Three frames of different sizes; the middle one with padded rows.
  std::vector<std::vector<uint8_t>> pixels;
  std::vector<CameraImage> images() {
    const int64_t sizes[3][3] = {{40, 50, 150}, {30, 20, 64}, {17, 33, 99}};  // height, width, row stride
    pixels.clear();
    std::vector<CameraImage> out;
    for (int i = 0; i < 3; ++i) {
      const auto& [h, w, stride] = sizes[i];
      std::vector<uint8_t> p(size_t(h * stride));
      std::mt19937 rng(uint32_t(i + 1));
      for (uint8_t& v : p) v = uint8_t(rng());
      pixels.push_back(std::move(p));
      out.push_back({pixels.back().data(), h, w, stride});
    }
    return out;
  }
};
testing::TempDir* ImageCalls::dir_ = nullptr;

TEST_F(ImageCalls, EqualTheCallOnTheirLatentAndReturnCanvasAndLatent) {
  auto model = load("images.wamb", 2);
  const ModelInfo& info = model->info();
  EXPECT_TRUE(info.has_encoder);
  EXPECT_EQ(info.cameras, (std::vector<std::string>{"head", "left", "right"}));
  Session session(model);
  const size_t chunk = size_t(info.horizon * info.action_dim);
  std::vector<float> noise = testing::random_floats(chunk, 1), text = testing::random_floats(size_t(info.text_len * info.text_dim), 2),
                     state = testing::random_floats(size_t(info.proprio_dim), 3);
  std::vector<float> action_images(chunk), action_latent(chunk);
  std::vector<uint8_t> canvas(size_t(info.canvas_height * info.canvas_width * 3));
  std::vector<float> latent(size_t(info.latent_channels * info.latent_h * info.latent_w));
  const std::vector<CameraImage> frames = images();
  Outputs out;
  out.action = action_images, out.canvas = canvas, out.obs_latent = latent;
  session.run(call(noise, text, state, {}, frames), out, {});
  EXPECT_GT(out.encoder_ms, 0);
  EXPECT_GE(out.call_ms, out.encoder_ms + out.canvas_ms);
  // The canvas is runtime/canvas.h's of the same frames.
  std::vector<RgbView> views;
  for (const CameraImage& f : frames) views.push_back({f.rgb, f.height, f.width, f.row_stride});
  const RgbImage expected = build_canvas(*model->engine().config().canvas, views);
  EXPECT_EQ(canvas, expected.pixels);
  // The same call on the returned latent, in a fresh session and on a bundle without the encoder.
  for (const char* bundle : {"images.wamb", "latent.wamb"}) {
    auto other = load(bundle, 2);
    Session fresh(other);
    Outputs o;
    o.action = action_latent;
    fresh.run(call(noise, text, state, latent, {}), o, {});
    EXPECT_EQ(std::memcmp(action_images.data(), action_latent.data(), chunk * sizeof(float)), 0) << bundle;
    EXPECT_EQ(o.budget, out.budget);
  }
}

TEST_F(ImageCalls, BadImageInputIsAnErrorNamingIt) {
  auto model = load("images.wamb", 1);
  const ModelInfo& info = model->info();
  Session session(model);
  std::vector<float> noise(size_t(info.horizon * info.action_dim)), text(size_t(info.text_len * info.text_dim)),
      state(size_t(info.proprio_dim)), latent(size_t(info.latent_channels * info.latent_h * info.latent_w)), action(noise.size());
  Outputs out;
  out.action = action;
  std::vector<CameraImage> frames = images();
  EXPECT_TRUE(testing::throws_with([&] { session.run(call(noise, text, state, latent, frames), out, {}); },
                                   {"obs_latent", "as well as camera images"}));
  std::vector<CameraImage> two(frames.begin(), frames.begin() + 2);
  EXPECT_TRUE(testing::throws_with([&] { session.run(call(noise, text, state, {}, two), out, {}); },
                                   {"expected 3 images", "right"}));
  frames[1].row_stride = 10;
  EXPECT_TRUE(testing::throws_with([&] { session.run(call(noise, text, state, {}, frames), out, {}); },
                                   {"images[1]", "3 x width"}));
  frames = images();
  std::vector<uint8_t> small_canvas(5);
  out.canvas = small_canvas;
  EXPECT_TRUE(testing::throws_with([&] { session.run(call(noise, text, state, {}, frames), out, {}); }, {"canvas", "5"}));
  auto plain = load("latent.wamb", 1);
  Session without(plain);
  Outputs o;
  o.action = action;
  EXPECT_TRUE(testing::throws_with([&] { without.run(call(noise, text, state, {}, frames), o, {}); },
                                   {"has no image encoder", "--vae"}));
}

TEST_F(ImageCalls, TheCAbiTakesImagesAsTheCppApiDoes) {
  wam_model* model = nullptr;
  ASSERT_EQ(wam_model_load((*dir_ / "images.wamb").c_str(), nullptr, 2, &model), WAM_OK) << wam_last_error();
  wam_model_info info{};
  ASSERT_EQ(wam_model_get_info(model, &info), WAM_OK);
  EXPECT_EQ(info.has_encoder, 1);
  ASSERT_EQ(info.camera_count, 3u);
  EXPECT_STREQ(info.cameras[2], "right");
  wam_session* session = nullptr;
  ASSERT_EQ(wam_session_create(model, &session), WAM_OK);
  const size_t chunk = size_t(info.horizon * info.action_dim);
  std::vector<float> noise = testing::random_floats(chunk, 4), text = testing::random_floats(size_t(info.text_len * info.text_dim), 5),
                     state = testing::random_floats(size_t(info.proprio_dim), 6), action(chunk), action_cpp(chunk);
  std::vector<float> latent(size_t(info.latent_channels * info.latent_h * info.latent_w));
  const std::vector<CameraImage> frames = images();
  std::vector<wam_camera_image> c_frames;
  for (const CameraImage& f : frames) c_frames.push_back({f.rgb, f.height, f.width, f.row_stride});
  wam_inputs in{};
  in.noise = noise.data(), in.noise_count = noise.size(), in.text = text.data(), in.text_count = text.size();
  in.state = state.data(), in.state_count = state.size(), in.images = c_frames.data(), in.image_count = c_frames.size();
  wam_outputs out{};
  out.action = action.data(), out.action_count = action.size(), out.obs_latent = latent.data(), out.obs_latent_count = latent.size();
  ASSERT_EQ(wam_session_run(session, &in, &out, nullptr), WAM_OK) << wam_last_error();
  EXPECT_GT(out.encoder_ms, 0);
  auto cpp = load("images.wamb", 2);
  Session s(cpp);
  Outputs o;
  o.action = action_cpp;
  s.run(call(noise, text, state, {}, frames), o, {});
  EXPECT_EQ(std::memcmp(action.data(), action_cpp.data(), chunk * sizeof(float)), 0);
  in.obs_latent = latent.data(), in.obs_latent_count = latent.size();  // both: refused
  EXPECT_NE(wam_session_run(session, &in, &out, nullptr), WAM_OK);
  EXPECT_NE(std::string(wam_last_error()).find("as well as camera images"), std::string::npos) << wam_last_error();
  wam_session_free(session);
  wam_model_free(model);
}

}  // namespace
}  // namespace wam
