#include "importer/wan_vae.h"

#include <map>
#include <set>
#include <vector>

#include "base/error.h"
#include "importer/safetensors.h"

namespace wam {
namespace {

// The encoder's tensors (upstream names, without `model.`) and their shapes for base width `d` and latent
// channels `z`: Encoder3d_38 with dim_mult [1, 2, 4, 4], two residual blocks per stage, no attention in the
// stages, downsampling in the first three (temporal in stages 1 and 2), then VideoVAE38_.conv1.
struct Expected {
  std::map<std::string, Shape> used;     // read on one frame
  std::map<std::string, Shape> unused;   // present in the checkpoint, never run on one frame
};

Expected expected_tensors(int64_t d, int64_t z) {
  Expected e;
  auto conv3 = [](int64_t co, int64_t ci) { return Shape{co, ci, 3, 3, 3}; };
  auto residual = [&](const std::string& p, int64_t ci, int64_t co) {
    e.used[p + "residual.0.gamma"] = {ci, 1, 1, 1};
    e.used[p + "residual.2.weight"] = conv3(co, ci);
    e.used[p + "residual.2.bias"] = {co};
    e.used[p + "residual.3.gamma"] = {co, 1, 1, 1};
    e.used[p + "residual.6.weight"] = conv3(co, co);
    e.used[p + "residual.6.bias"] = {co};
    if (ci != co) {
      e.used[p + "shortcut.weight"] = {co, ci, 1, 1, 1};
      e.used[p + "shortcut.bias"] = {co};
    }
  };
  e.used["encoder.conv1.weight"] = conv3(d, 12);
  e.used["encoder.conv1.bias"] = {d};
  const int64_t dims[] = {d, d, 2 * d, 4 * d, 4 * d};
  for (int i = 0; i < 4; ++i) {
    const std::string p = cat("encoder.downsamples.", i, ".downsamples.");
    residual(p + "0.", dims[i], dims[i + 1]);
    residual(p + "1.", dims[i + 1], dims[i + 1]);
    if (i < 3) {
      const int64_t c = dims[i + 1];
      e.used[p + "2.resample.1.weight"] = {c, c, 3, 3};
      e.used[p + "2.resample.1.bias"] = {c};
      if (i > 0) {  // temporal downsampling: its conv waits for a second frame
        e.unused[p + "2.time_conv.weight"] = {c, c, 3, 1, 1};
        e.unused[p + "2.time_conv.bias"] = {c};
      }
    }
  }
  const int64_t c = 4 * d;
  residual("encoder.middle.0.", c, c);
  e.used["encoder.middle.1.norm.gamma"] = {c, 1, 1};
  e.used["encoder.middle.1.to_qkv.weight"] = {3 * c, c, 1, 1};
  e.used["encoder.middle.1.to_qkv.bias"] = {3 * c};
  e.used["encoder.middle.1.proj.weight"] = {c, c, 1, 1};
  e.used["encoder.middle.1.proj.bias"] = {c};
  residual("encoder.middle.2.", c, c);
  e.used["encoder.head.0.gamma"] = {c, 1, 1, 1};
  e.used["encoder.head.2.weight"] = conv3(2 * z, c);
  e.used["encoder.head.2.bias"] = {2 * z};
  e.used["conv1.weight"] = {2 * z, 2 * z, 1, 1, 1};
  e.used["conv1.bias"] = {2 * z};
  e.unused["conv2.weight"] = {z, z, 1, 1, 1};
  e.unused["conv2.bias"] = {z};
  return e;
}

// W[Co, Ci, (3,) kh, kw] -> [Co, kh, kw, Ci], the last temporal tap of a 3D kernel. `channel` maps an engine
// input channel to upstream's (identity but for the first conv).
Tensor conv_ohwi(const Tensor& w, const std::vector<int64_t>& channel = {}) {
  const bool temporal = w.rank() == 5;
  const int64_t co = w.dim(0), ci = w.dim(1), kh = w.dim(temporal ? 3 : 2), kw = w.dim(temporal ? 4 : 3);
  const int64_t kt = temporal ? w.dim(2) : 1;
  const std::vector<float> v = w.to_f32();
  std::vector<float> out(size_t(co * kh * kw * ci));
  for (int64_t o = 0; o < co; ++o)
    for (int64_t y = 0; y < kh; ++y)
      for (int64_t x = 0; x < kw; ++x)
        for (int64_t i = 0; i < ci; ++i) {
          const int64_t source = channel.empty() ? i : channel[size_t(i)];
          out[size_t(((o * kh + y) * kw + x) * ci + i)] = v[size_t((((o * ci + source) * kt + (kt - 1)) * kh + y) * kw + x)];
        }
  return Tensor::from_f32({co, kh, kw, ci}, out);
}

// The first `rows` rows of w, flattened to [rows, numel / dim(0)] (1x1 convs as Linear weights, gammas [C]).
Tensor rows_2d(const Tensor& w, int64_t rows, bool vector = false) {
  const int64_t k = w.numel() / w.dim(0);
  std::vector<float> v = w.to_f32();
  v.resize(size_t(rows * k));
  return vector ? Tensor::from_f32({rows}, v) : Tensor::from_f32({rows, k}, v);
}

}  // namespace

WanVaeEncoder load_wan_vae_encoder(const std::filesystem::path& path) {
  WanVaeEncoder vae;
  vae.file = path;
  const std::string where = path.string();
  const SafetensorsFile file = with_context(where, [&] { return SafetensorsFile::open(path); });
  // All names prefixed with `model.` (FastWAM's module), or none.
  size_t prefixed = 0;
  for (const SafetensorsEntry& e : file.entries()) prefixed += e.name.rfind("model.", 0) == 0;
  if (prefixed && prefixed != file.entries().size())
    fail(where, ": ", prefixed, " of ", file.entries().size(), " tensor names start with 'model.' and the others do not (expected all or none)");
  vae.prefixed = prefixed > 0;
  const std::string prefix = vae.prefixed ? "model." : "";
  auto shape_of = [&](const std::string& name) -> const Shape& {
    if (!file.contains(prefix + name))
      fail(where, ": tensor '", prefix + name, "' is missing (is this the Wan2.2 VAE, Wan2.2_VAE.safetensors?)");
    return file.entry(prefix + name).shape;
  };
  const Shape& first = shape_of("encoder.conv1.weight");
  const Shape& head = shape_of("encoder.head.2.weight");
  if (first.size() != 5 || first[1] != 12 || head.size() != 5 || head[0] % 2 != 0)
    fail(where, ": encoder.conv1.weight ", shape_str(first), " and encoder.head.2.weight ", shape_str(head),
         " are not the Wan2.2 VAE's [dim, 12, 3, 3, 3] and [2 z, 4 dim, 3, 3, 3]");
  vae.dim = first[0], vae.z = head[0] / 2;
  const Expected expected = expected_tensors(vae.dim, vae.z);

  std::vector<std::string> unknown;
  for (const SafetensorsEntry& e : file.entries()) {
    const std::string name = e.name.substr(prefix.size());
    const bool used = expected.used.count(name), unused = expected.unused.count(name);
    if (!used && !unused && name.rfind("decoder.", 0) != 0) {
      unknown.push_back(e.name);
      continue;
    }
    if (e.dtype != DType::F32 && e.dtype != DType::BF16 && e.dtype != DType::F16)
      fail(where, ": tensor '", e.name, "' is ", dtype_name(e.dtype), ", expected a float (F32, BF16 or F16)");
    if (used || unused) {
      const Shape& want = used ? expected.used.at(name) : expected.unused.at(name);
      if (e.shape != want)
        fail(where, ": tensor '", e.name, "' has shape ", shape_str(e.shape), ", expected ", shape_str(want), " (dim ", vae.dim,
             ", z ", vae.z, " from encoder.conv1.weight and encoder.head.2.weight)");
    }
    if (!used) ++vae.ignored;
  }
  if (!unknown.empty()) {
    std::string list;
    for (size_t i = 0; i < unknown.size() && i < 5; ++i) list += (i ? ", '" : "'") + unknown[i] + "'";
    fail(where, ": ", unknown.size(), " unknown tensor", unknown.size() > 1 ? "s" : "", " (", list, unknown.size() > 5 ? ", ..." : "",
         "): not the Wan2.2 VAE's encoder, decoder, conv1 or conv2");
  }

  for (const auto& [name, shape] : expected.used) {
    shape_of(name);  // present (the loop above checked the shapes of those that are)
    const Tensor t = file.tensor(prefix + name);
    const bool vector = name.ends_with(".bias") || name.ends_with(".gamma");
    Tensor engine;
    if (name == "encoder.conv1.weight") {
      // Engine channel c*4 + q*2 + r (Patchify: row offset q, then column offset r) is upstream's c*4 + r*2 + q.
      std::vector<int64_t> channel(12);
      for (int64_t c = 0; c < 3; ++c)
        for (int64_t q = 0; q < 2; ++q)
          for (int64_t r = 0; r < 2; ++r) channel[size_t(c * 4 + q * 2 + r)] = c * 4 + r * 2 + q;
      engine = conv_ohwi(t, channel);
    } else if (name.starts_with("conv1.")) {
      engine = rows_2d(t, vae.z, vector);  // mu's rows
    } else if (vector) {
      engine = rows_2d(t, shape[0], true);  // [C] (gammas are [C, 1, 1(, 1)])
    } else if (shape.back() == 3) {
      engine = conv_ohwi(t);  // 3x3 (x3)
    } else {
      engine = rows_2d(t, shape[0]);  // 1x1 (x1): a Linear's [Co, Ci]
    }
    vae.weights["vae." + name] = std::move(engine);
  }
  return vae;
}

}  // namespace wam
