#include "graph/builders/wan_vae.h"

#include <cmath>

#include "base/error.h"

namespace wam {
namespace {

class EncoderBuilder {
 public:
  explicit EncoderBuilder(Graph& g) : g_(g) {}

  ValueId weight(const std::string& name, Shape shape) { return g_.add_weight("vae." + name, std::move(shape)); }

  // RMS_norm(channel_first) = F.normalize(x over channels) * sqrt(C) * gamma = x / max(sqrt(mean(x^2)), 1e-12 /
  // sqrt(C)) * gamma. As RMSNorm's x / sqrt(mean(x^2) + eps) with eps = 1e-24 / C: the two agree wherever
  // mean(x^2) is not within a few ulps of 1e-24 / C (there, both are x * 1e12-ish of a zero row's noise), and
  // both give 0 on a zero row.
  ValueId norm(const std::string& gamma, ValueId x) {
    const int64_t c = g_.value(x).shape.back();
    return g_.add_node(Op::RMSNorm, gamma + ":norm", {x, weight(gamma, {c})}, Attrs().set("eps", 1e-24 / double(c)));
  }

  // CausalConv3d(k = 3, padding 1) on one frame: its last temporal tap, a 3x3 conv with zero padding 1.
  ValueId conv3(const std::string& path, ValueId x, int64_t out) {
    const int64_t in = g_.value(x).shape.back();
    return g_.add_node(Op::Conv2d, path, {x, weight(path + ".weight", {out, 3, 3, in}), weight(path + ".bias", {out})},
                       Attrs().set("stride", 1.0).set("pad", Shape{1, 1, 1, 1}));
  }

  ValueId linear(const std::string& path, ValueId x, int64_t out) {
    const int64_t in = g_.value(x).shape.back();
    return g_.add_node(Op::Linear, path, {x, weight(path + ".weight", {out, in}), weight(path + ".bias", {out})});
  }

  ValueId silu(const std::string& name, ValueId x) { return g_.add_node(Op::SiLU, name, {x}); }

  // ResidualBlock: shortcut(x) + conv(SiLU(RS(conv(SiLU(RS(x)))))); the shortcut a 1x1 conv when widths differ.
  ValueId residual(const std::string& p, ValueId x, int64_t out) {
    const int64_t in = g_.value(x).shape.back();
    ValueId y = conv3(p + "residual.2", silu(p + "residual.1", norm(p + "residual.0.gamma", x)), out);
    y = conv3(p + "residual.6", silu(p + "residual.4", norm(p + "residual.3.gamma", y)), out);
    const ValueId h = in == out ? x : linear(p + "shortcut", x, out);
    return g_.add_node(Op::Add, p + "out", {h, y});
  }

  // AvgDown3D on one frame (spec 1.1): a 2x2 average; with temporal factor 2 its output channels interleave a
  // zero (the padded frame's group) before each average: out[2c] = 0, out[2c + 1] = avg[c].
  ValueId avg_down(const std::string& p, ValueId x, bool temporal) {
    const ValueId avg = g_.add_node(Op::AvgPool2d, p + "avg", {x}, Attrs().set("kernel", 2.0));
    if (!temporal) return avg;
    const Shape s = g_.value(avg).shape;
    const Shape split{s[0], s[1], s[2], 1};
    const ValueId zeros = g_.add_constant(p + "zero_frame", Tensor::zeros(DType::F32, split));
    const ValueId a = g_.add_node(Op::Reshape, p + "avg4", {avg}, Attrs().set("shape", split));
    const ValueId pairs = g_.add_node(Op::Concat, p + "interleave", {zeros, a}, Attrs().set("axis", 3.0));
    return g_.add_node(Op::Reshape, p + "shortcut", {pairs}, Attrs().set("shape", Shape{s[0], s[1], 2 * s[2]}));
  }

 private:
  Graph& g_;
};

}  // namespace

Graph build_wan_vae_encoder(const WanVaeShape& s) {
  if (s.height <= 0 || s.width <= 0 || s.height % 16 || s.width % 16)
    fail("VAE encoder: the canvas ", s.height, " x ", s.width, " is not a multiple of 16 (2x2 patches, then three 2x downsamplings)");
  if (int64_t(s.latent_mean.size()) != s.z || int64_t(s.latent_std.size()) != s.z)
    fail("VAE encoder: ", s.latent_mean.size(), " latent means and ", s.latent_std.size(), " stds for ", s.z, " latent channels");
  Graph g("encoder");
  EncoderBuilder b(g);
  const int64_t d = s.dim;
  const ValueId pixels = g.add_input("pixels", DType::F32, {3, 1, s.height, s.width});
  // patchify(x, 2): 12 channels per 2x2 patch (the weight's channels are in Patchify's order, importer/wan_vae.h).
  ValueId x = g.add_node(Op::Patchify, "vae.patchify", {pixels}, Attrs().set("patch", Shape{1, 2, 2}));
  x = g.add_node(Op::Reshape, "vae.patches", {x}, Attrs().set("shape", Shape{s.height / 2, s.width / 2, 12}));
  x = b.conv3("encoder.conv1", x, d);
  const int64_t dims[] = {d, d, 2 * d, 4 * d, 4 * d};
  for (int i = 0; i < 4; ++i) {
    const std::string p = cat("encoder.downsamples.", i, ".downsamples.");
    ValueId y = b.residual(p + "0.", x, dims[i + 1]);
    y = b.residual(p + "1.", y, dims[i + 1]);
    ValueId shortcut = x;
    if (i < 3) {
      // Resample38 (ZeroPad2d (0, 1, 0, 1), then a 3x3 stride-2 conv); its time_conv never runs on one frame.
      const std::string r = p + "2.resample.1";
      const int64_t c = dims[i + 1];
      y = g.add_node(Op::Conv2d, r, {y, b.weight(r + ".weight", {c, 3, 3, c}), b.weight(r + ".bias", {c})},
                     Attrs().set("stride", 2.0).set("pad", Shape{0, 0, 1, 1}));
      shortcut = b.avg_down(cat("encoder.downsamples.", i, "."), x, i > 0);
    }
    x = g.add_node(Op::Add, cat("encoder.downsamples.", i, ".out"), {y, shortcut});
  }
  const int64_t c = 4 * d;
  x = b.residual("encoder.middle.0.", x, c);
  {  // AttentionBlock: one head over every position, no mask, scale 1 / sqrt(C).
    const Shape grid = g.value(x).shape;
    const int64_t tokens = grid[0] * grid[1];
    ValueId qkv = b.linear("encoder.middle.1.to_qkv", b.norm("encoder.middle.1.norm.gamma", x), 3 * c);
    qkv = g.add_node(Op::Reshape, "encoder.middle.1.qkv", {qkv}, Attrs().set("shape", Shape{tokens, 3 * c}));
    ValueId part[3];
    for (int j = 0; j < 3; ++j)
      part[j] = g.add_node(Op::Slice, cat("encoder.middle.1.", "qkv"[j]), {qkv},
                           Attrs().set("axis", 1.0).set("start", double(j * c)).set("length", double(c)));
    ValueId a = g.add_node(Op::Attention, "encoder.middle.1.attention", {part[0], part[1], part[2]},
                           Attrs().set("heads", 1.0).set("head_dim", double(c)));
    a = b.linear("encoder.middle.1.proj", a, c);
    a = g.add_node(Op::Reshape, "encoder.middle.1.grid", {a}, Attrs().set("shape", grid));
    x = g.add_node(Op::Add, "encoder.middle.1.out", {x, a});
  }
  x = b.residual("encoder.middle.2.", x, c);
  x = b.conv3("encoder.head.2", b.silu("encoder.head.1", b.norm("encoder.head.0.gamma", x)), 2 * s.z);
  // VideoVAE38_.conv1, mu's half (the importer kept its rows), then z = (mu - mean) * (1 / std), the
  // reciprocal in fp32 as upstream computes it.
  x = b.linear("conv1", x, s.z);
  std::vector<float> inv_std(size_t(s.z));
  for (int64_t i = 0; i < s.z; ++i) {
    if (!(s.latent_std[size_t(i)] > 0) || !std::isfinite(s.latent_std[size_t(i)]))
      fail("VAE encoder: latent std[", i, "] = ", s.latent_std[size_t(i)], " (must be positive and finite)");
    inv_std[size_t(i)] = 1.0f / s.latent_std[size_t(i)];
  }
  x = g.add_node(Op::Sub, "vae.center", {x, g.add_constant("vae.latent_mean", Tensor::from_f32({s.z}, s.latent_mean))});
  x = g.add_node(Op::Mul, "vae.scale", {x, g.add_constant("vae.latent_inv_std", Tensor::from_f32({s.z}, inv_std))});
  x = g.add_node(Op::Transpose, "vae.channels_first", {x}, Attrs().set("perm", Shape{2, 0, 1}));
  x = g.add_node(Op::Reshape, "obs_latent", {x}, Attrs().set("shape", Shape{s.z, 1, s.height / 16, s.width / 16}));
  g.add_output("obs_latent", x);
  return g;
}

}  // namespace wam
