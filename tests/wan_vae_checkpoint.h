// A Wan2.2 VAE checkpoint for tests: upstream's encoder names and 3D shapes at any width, random values, plus a
// few tensors an importer must ignore (conv2, a decoder tensor). Written with write_safetensors it is a file
// `wam convert --vae` takes (tests/runtime/vae_encoder_test.cpp, tests/tools/cli_test.cpp).
#pragma once

#include <cmath>
#include <random>
#include <string>
#include <utility>
#include <vector>

#include "base/error.h"
#include "base/tensor.h"

namespace wam::testing {

// A checkpoint in upstream's names and 3D shapes, base width d, z latent channels, random values.
inline std::vector<std::pair<std::string, Tensor>> wan_vae_checkpoint(int64_t d, int64_t z, uint32_t seed, const std::string& prefix = "") {
  std::vector<std::pair<std::string, Tensor>> t;
  std::mt19937 rng(seed);
  auto add = [&](const std::string& name, Shape shape, double scale, double offset = 0) {
    std::normal_distribution<float> dist(0.0f, 1.0f);
    std::vector<float> v(size_t(numel(shape)));
    for (float& x : v) x = float(offset + scale * dist(rng));
    t.emplace_back(prefix + name, Tensor::from_f32(shape, v));
  };
  auto conv3 = [&](const std::string& p, int64_t co, int64_t ci) {
    add(p + ".weight", {co, ci, 3, 3, 3}, 1.0 / std::sqrt(double(ci * 9)));
    add(p + ".bias", {co}, 0.1);
  };
  auto residual = [&](const std::string& p, int64_t ci, int64_t co) {
    add(p + "residual.0.gamma", {ci, 1, 1, 1}, 0.1, 1.0);
    conv3(p + "residual.2", co, ci);
    add(p + "residual.3.gamma", {co, 1, 1, 1}, 0.1, 1.0);
    conv3(p + "residual.6", co, co);
    if (ci != co) add(p + "shortcut.weight", {co, ci, 1, 1, 1}, 1.0 / std::sqrt(double(ci))), add(p + "shortcut.bias", {co}, 0.1);
  };
  conv3("encoder.conv1", d, 12);
  const int64_t dims[] = {d, d, 2 * d, 4 * d, 4 * d};
  for (int i = 0; i < 4; ++i) {
    const std::string p = cat("encoder.downsamples.", i, ".downsamples.");
    residual(p + "0.", dims[i], dims[i + 1]);
    residual(p + "1.", dims[i + 1], dims[i + 1]);
    if (i < 3) {
      add(p + "2.resample.1.weight", {dims[i + 1], dims[i + 1], 3, 3}, 1.0 / std::sqrt(double(9 * dims[i + 1])));
      add(p + "2.resample.1.bias", {dims[i + 1]}, 0.1);
      if (i > 0) add(p + "2.time_conv.weight", {dims[i + 1], dims[i + 1], 3, 1, 1}, 0.1), add(p + "2.time_conv.bias", {dims[i + 1]}, 0.1);
    }
  }
  const int64_t c = 4 * d;
  residual("encoder.middle.0.", c, c);
  add("encoder.middle.1.norm.gamma", {c, 1, 1}, 0.1, 1.0);
  add("encoder.middle.1.to_qkv.weight", {3 * c, c, 1, 1}, 1.0 / std::sqrt(double(c)));
  add("encoder.middle.1.to_qkv.bias", {3 * c}, 0.1);
  add("encoder.middle.1.proj.weight", {c, c, 1, 1}, 1.0 / std::sqrt(double(c)));
  add("encoder.middle.1.proj.bias", {c}, 0.1);
  residual("encoder.middle.2.", c, c);
  add("encoder.head.0.gamma", {c, 1, 1, 1}, 0.1, 1.0);
  conv3("encoder.head.2", 2 * z, c);
  add("conv1.weight", {2 * z, 2 * z, 1, 1, 1}, 1.0 / std::sqrt(double(2 * z)));
  add("conv1.bias", {2 * z}, 0.1);
  add("conv2.weight", {z, z, 1, 1, 1}, 0.1);
  add("conv2.bias", {z}, 0.1);
  add("decoder.conv1.weight", {4 * d, z, 3, 3, 3}, 0.1);
  return t;
}

}  // namespace wam::testing
