// The reference executor op by op, against values computed by hand (or by explicit loops written here
// independently of the executor) on tiny tensors; NaN propagation; binding errors.
#include <gtest/gtest.h>

#include <cmath>
#include <complex>
#include <functional>
#include <limits>
#include <string>
#include <vector>

#include "base/error.h"
#include "engine/reference_executor.h"
#include "graph/ir.h"
#include "tests/test_util.h"

namespace wam {
namespace {

using testing::throws_with;

using testing::all_close;

constexpr float kNaN = std::numeric_limits<float>::quiet_NaN();

Tensor u8(Shape shape, const std::vector<uint8_t>& values) {
  Tensor t = Tensor::zeros(DType::U8, std::move(shape));
  for (size_t i = 0; i < values.size(); ++i) t.mutable_data_as<uint8_t>()[i] = values[i];
  return t;
}

Tensor f32(Shape shape, const std::vector<float>& values) { return Tensor::from_f32(std::move(shape), values); }

std::vector<float> iota(size_t n, float start = 0.0f, float step = 1.0f) {
  std::vector<float> v(n);
  for (size_t i = 0; i < n; ++i) v[i] = start + step * float(i);
  return v;
}

// Deterministic small values without a pattern the ops could accidentally match.
std::vector<float> wobble(size_t n, float phase = 0.0f) {
  std::vector<float> v(n);
  for (size_t i = 0; i < n; ++i) v[i] = float(std::sin(1.7 * double(i) + phase) * 0.9 + 0.05 * double(i % 3));
  return v;
}

// A graph under construction with its bindings; run() evaluates one output.
struct Case {
  Graph g{"case"};
  TensorMap inputs, weights;

  ValueId input(const std::string& name, const Tensor& t) {
    inputs[name] = t;
    return g.add_input(name, t.dtype(), t.shape());
  }
  ValueId weight(const std::string& name, const Tensor& t) {
    weights[name] = t;
    return g.add_weight(name, t.shape());
  }
  ValueId node(Op op, const std::string& name, std::vector<ValueId> in, Attrs attrs = {}) {
    return g.add_node(op, name, std::move(in), std::move(attrs));
  }
  Tensor run(ValueId out) {
    g.add_output("out", out);
    TensorMap result = run_reference(g, weights, inputs);
    EXPECT_EQ(result.size(), 1u);
    EXPECT_EQ(result.at("out").dtype(), DType::F32);
    return result.at("out");
  }
  // One node on the given inputs.
  Tensor op(Op op, std::vector<ValueId> in, Attrs attrs = {}) { return run(node(op, "y", std::move(in), std::move(attrs))); }
};

// ---- Linear ----

TEST(ReferenceLinear, WithBias) {
  Case c;
  // x [2, 3], w [2, 3], b [2]: y = x w^T + b.
  const ValueId x = c.input("x", f32({2, 3}, {1, 2, 3, 4, 5, 6}));
  const ValueId w = c.weight("w", f32({2, 3}, {1, 0, -1, 0.5, 0.5, 0.5}));
  const ValueId b = c.weight("b", f32({2}, {10, -10}));
  const Tensor y = c.op(Op::Linear, {x, w, b});
  EXPECT_EQ(y.shape(), (Shape{2, 2}));
  EXPECT_EQ(y.to_f32(), (std::vector<float>{1 - 3 + 10, 3 - 10, 4 - 6 + 10, 7.5f - 10}));
}

TEST(ReferenceLinear, WithoutBiasOnRank3Input) {
  Case c;
  const ValueId x = c.input("x", f32({2, 1, 2}, {1, 2, 3, 4}));
  const ValueId w = c.weight("w", f32({3, 2}, {1, 1, 2, 0, 0, -1}));
  const Tensor y = c.op(Op::Linear, {x, w});
  EXPECT_EQ(y.shape(), (Shape{2, 1, 3}));
  EXPECT_EQ(y.to_f32(), (std::vector<float>{3, 2, -2, 7, 6, -4}));
}

TEST(ReferenceLinear, Rank5WeightFlattensTrailingDims) {
  Case c;
  const int64_t N = 3, C = 2, kf = 1, kh = 2, kw = 2, K = C * kf * kh * kw, M = 4;
  const std::vector<float> xv = wobble(size_t(M * K)), wv = wobble(size_t(N * K), 0.3f), bv = {0.1f, -0.2f, 0.3f};
  const ValueId x = c.input("x", f32({M, K}, xv));
  const ValueId w = c.weight("w", f32({N, C, kf, kh, kw}, wv));
  const ValueId b = c.weight("b", f32({N}, bv));
  const Tensor y = c.op(Op::Linear, {x, w, b});
  ASSERT_EQ(y.shape(), (Shape{M, N}));
  std::vector<float> expected(size_t(M * N));
  for (int64_t m = 0; m < M; ++m)
    for (int64_t n = 0; n < N; ++n) {
      double acc = bv[n];
      int64_t k = 0;
      for (int64_t ci = 0; ci < C; ++ci)
        for (int64_t a = 0; a < kf; ++a)
          for (int64_t h = 0; h < kh; ++h)
            for (int64_t ww = 0; ww < kw; ++ww, ++k)
              acc += double(xv[m * K + k]) * double(wv[(((n * C + ci) * kf + a) * kh + h) * kw + ww]);
      expected[m * N + n] = float(acc);
    }
  EXPECT_TRUE(all_close(y.to_f32(), expected, 1e-6, 1e-6));
}

// ---- broadcasting binaries ----

TEST(ReferenceBinary, RowBroadcast) {
  Case c;
  const ValueId a = c.input("a", f32({2, 3}, {1, 2, 3, 4, 5, 6}));
  const ValueId b = c.input("b", f32({3}, {10, 20, 30}));
  EXPECT_EQ(c.op(Op::Add, {a, b}).to_f32(), (std::vector<float>{11, 22, 33, 14, 25, 36}));
}

TEST(ReferenceBinary, SubBroadcastsTheFirstOperand) {
  Case c;
  const ValueId a = c.input("a", f32({3}, {10, 20, 30}));
  const ValueId b = c.input("b", f32({2, 3}, {1, 2, 3, 4, 5, 6}));
  EXPECT_EQ(c.op(Op::Sub, {a, b}).to_f32(), (std::vector<float>{9, 18, 27, 6, 15, 24}));
}

TEST(ReferenceBinary, OuterProductBroadcast) {
  Case c;
  const ValueId a = c.input("a", f32({2, 1}, {2, 3}));
  const ValueId b = c.input("b", f32({1, 3}, {1, 10, 100}));
  const Tensor y = c.op(Op::Mul, {a, b});
  EXPECT_EQ(y.shape(), (Shape{2, 3}));
  EXPECT_EQ(y.to_f32(), (std::vector<float>{2, 20, 200, 3, 30, 300}));
}

TEST(ReferenceBinary, ScalarLikeBroadcast) {
  Case c;
  const ValueId a = c.input("a", f32({2, 2}, {1, 2, 3, 4}));
  const ValueId b = c.input("b", f32({1}, {-1}));
  EXPECT_EQ(c.op(Op::Sub, {a, b}).to_f32(), (std::vector<float>{2, 3, 4, 5}));
}

// The Wan modulation: modulation [1, 6, C] + time_projection [6C] read as [1, 6, C].
TEST(ReferenceBinary, ModulationPlusReshapedProjection) {
  Case c;
  const int64_t C = 3;
  const std::vector<float> mv = iota(6 * C), pv = iota(6 * C, 100.0f, 10.0f);
  const ValueId m = c.weight("modulation", f32({1, 6, C}, mv));
  const ValueId p = c.input("projection", f32({6 * C}, pv));
  const ValueId rows = c.node(Op::Reshape, "rows", {p}, Attrs().set("shape", Shape{1, 6, C}));
  const Tensor y = c.run(c.node(Op::Add, "e", {m, rows}));
  ASSERT_EQ(y.shape(), (Shape{1, 6, C}));
  for (size_t i = 0; i < mv.size(); ++i) EXPECT_EQ(y.to_f32()[i], mv[i] + pv[i]) << i;
}

TEST(ReferenceBinary, BroadcastOverAMiddleDim) {
  Case c;
  // [2, 1, 2] * [3, 1]: out [2, 3, 2], out[i, j, k] = a[i, 0, k] * b[j, 0].
  const ValueId a = c.input("a", f32({2, 1, 2}, {1, 2, 3, 4}));
  const ValueId b = c.input("b", f32({3, 1}, {1, 10, 100}));
  const Tensor y = c.op(Op::Mul, {a, b});
  ASSERT_EQ(y.shape(), (Shape{2, 3, 2}));
  EXPECT_EQ(y.to_f32(), (std::vector<float>{1, 2, 10, 20, 100, 200, 3, 4, 30, 40, 300, 400}));
}

// ---- elementwise ----

TEST(ReferenceElementwise, Affine) {
  Case c;
  const ValueId x = c.input("x", f32({3}, {-1, 0, 2.5}));
  EXPECT_EQ(c.op(Op::Affine, {x}, Attrs().set("alpha", 2.0).set("beta", -1.0)).to_f32(), (std::vector<float>{-3, -1, 4}));
}

TEST(ReferenceElementwise, Activations) {
  const std::vector<float> xs = {-3.0f, -1.0f, -0.25f, 0.0f, 0.5f, 1.0f, 4.0f};
  auto run = [&](Op op) {
    Case c;
    return c.op(op, {c.input("x", f32({int64_t(xs.size())}, xs))}).to_f32();
  };
  std::vector<float> silu, sigmoid, gelu_tanh, gelu_erf;
  for (float xf : xs) {
    const double x = xf, s = 1.0 / (1.0 + std::exp(-x));
    sigmoid.push_back(float(s));
    silu.push_back(float(x * s));
    gelu_tanh.push_back(float(0.5 * x * (1.0 + std::tanh(0.7978845608028654 * (x + 0.044715 * x * x * x)))));
    gelu_erf.push_back(float(0.5 * x * std::erfc(-x / 1.4142135623730951)));  // Phi via erfc: an independent form
  }
  EXPECT_TRUE(all_close(run(Op::SiLU), silu, 1e-7, 1e-6));
  EXPECT_TRUE(all_close(run(Op::Sigmoid), sigmoid, 1e-7, 1e-6));
  EXPECT_TRUE(all_close(run(Op::GeluTanh), gelu_tanh, 1e-7, 1e-6));
  EXPECT_TRUE(all_close(run(Op::GeluErf), gelu_erf, 1e-7, 1e-6));
  // Known values: GELU(1) = Phi(1) = 0.8413447; the tanh form gives 0.8411920; sigmoid(0) = 0.5.
  EXPECT_NEAR(run(Op::GeluErf)[5], 0.8413447460685429, 1e-7);
  EXPECT_NEAR(run(Op::GeluTanh)[5], 0.8411919906082768, 1e-7);
  EXPECT_EQ(run(Op::Sigmoid)[3], 0.5f);
  EXPECT_EQ(run(Op::SiLU)[3], 0.0f);
  // The two GELUs differ (the tanh form is an approximation).
  EXPECT_NE(run(Op::GeluErf)[0], run(Op::GeluTanh)[0]);
}

// ---- norms ----

TEST(ReferenceNorm, LayerNormWithoutAffine) {
  Case c;
  const double eps = 1e-6;
  const ValueId x = c.input("x", f32({2, 4}, {1, 2, 3, 4, -2, 0, 0, 2}));
  const Tensor y = c.op(Op::LayerNorm, {x}, Attrs().set("eps", eps));
  // Row 0: mean 2.5, variance 1.25. Row 1: mean 0, variance 2.
  const double s0 = 1.0 / std::sqrt(1.25 + eps), s1 = 1.0 / std::sqrt(2.0 + eps);
  EXPECT_TRUE(all_close(y.to_f32(), {float(-1.5 * s0), float(-0.5 * s0), float(0.5 * s0), float(1.5 * s0), float(-2 * s1), 0, 0, float(2 * s1)},
                        1e-7, 1e-6));
}

TEST(ReferenceNorm, LayerNormWithAffine) {
  Case c;
  const double eps = 0.25;  // large, so that a wrong eps shows
  const ValueId x = c.input("x", f32({1, 2}, {1, 3}));
  const ValueId w = c.weight("w", f32({2}, {2, -1}));
  const ValueId b = c.weight("b", f32({2}, {0.5, 1}));
  const Tensor y = c.op(Op::LayerNorm, {x, w, b}, Attrs().set("eps", eps));
  const double s = 1.0 / std::sqrt(1.0 + eps);  // mean 2, variance 1
  EXPECT_TRUE(all_close(y.to_f32(), {float(-s * 2 + 0.5), float(s * -1 + 1)}, 1e-7, 1e-6));
}

TEST(ReferenceNorm, LayerNormWithWeightOnly) {
  Case c;
  const ValueId x = c.input("x", f32({2}, {0, 2}));
  const ValueId w = c.weight("w", f32({2}, {3, 3}));
  const Tensor y = c.op(Op::LayerNorm, {x, w}, Attrs().set("eps", 0.0));
  EXPECT_TRUE(all_close(y.to_f32(), {-3, 3}, 1e-7, 1e-6));
}

TEST(ReferenceNorm, RMSNorm) {
  Case c;
  const double eps = 1e-6;
  const ValueId x = c.input("x", f32({2, 2}, {3, 4, 1, -1}));
  const ValueId w = c.weight("w", f32({2}, {1, 2}));
  const Tensor y = c.op(Op::RMSNorm, {x, w}, Attrs().set("eps", eps));
  const double r0 = 1.0 / std::sqrt(12.5 + eps), r1 = 1.0 / std::sqrt(1.0 + eps);  // no centering
  EXPECT_TRUE(all_close(y.to_f32(), {float(3 * r0), float(8 * r0), float(r1), float(-2 * r1)}, 1e-7, 1e-6));
}

// ---- attention ----

// softmax(q k^T / sqrt(D)) v for one head, with an optional allowed(i, j); all-masked rows give zeros.
std::vector<float> manual_attention(const std::vector<float>& q, const std::vector<float>& k, const std::vector<float>& v, int64_t Tq,
                                    int64_t Tk, int64_t D, const std::function<bool(int64_t, int64_t)>& allowed = {}) {
  std::vector<float> out(size_t(Tq * D), 0.0f);
  for (int64_t i = 0; i < Tq; ++i) {
    std::vector<double> p(size_t(Tk), 0.0);
    double sum = 0.0;
    for (int64_t j = 0; j < Tk; ++j) {
      if (allowed && !allowed(i, j)) continue;
      double dot = 0.0;
      for (int64_t d = 0; d < D; ++d) dot += double(q[i * D + d]) * double(k[j * D + d]);
      p[j] = std::exp(dot / std::sqrt(double(D)));
      sum += p[j];
    }
    if (sum == 0.0) continue;
    for (int64_t d = 0; d < D; ++d) {
      double acc = 0.0;
      for (int64_t j = 0; j < Tk; ++j) acc += p[j] / sum * double(v[j * D + d]);
      out[i * D + d] = float(acc);
    }
  }
  return out;
}

Attrs heads(int h, int d) { return Attrs().set("heads", double(h)).set("head_dim", double(d)); }

TEST(ReferenceAttention, SingleHeadIsASoftmax) {
  const int64_t Tq = 2, Tk = 3, D = 4;
  const auto qv = wobble(Tq * D), kv = wobble(Tk * D, 1.0f), vv = wobble(Tk * D, 2.0f);
  Case c;
  const Tensor y = c.op(Op::Attention, {c.input("q", f32({Tq, D}, qv)), c.input("k", f32({Tk, D}, kv)), c.input("v", f32({Tk, D}, vv))}, heads(1, D));
  EXPECT_TRUE(all_close(y.to_f32(), manual_attention(qv, kv, vv, Tq, Tk, D), 1e-6, 1e-5));
}

TEST(ReferenceAttention, HandComputedTwoKeys) {
  // q = [1, 0], keys [1, 0] and [0, 0], scale 1/sqrt(2): weights e^(1/sqrt2) : 1.
  Case c;
  const Tensor y = c.op(Op::Attention, {c.input("q", f32({1, 2}, {1, 0})), c.input("k", f32({2, 2}, {1, 0, 0, 0})),
                                        c.input("v", f32({2, 2}, {1, 0, 0, 1}))}, heads(1, 2));
  const double a = std::exp(1.0 / std::sqrt(2.0));
  EXPECT_TRUE(all_close(y.to_f32(), {float(a / (a + 1)), float(1 / (a + 1))}, 1e-7, 1e-6));
}

TEST(ReferenceAttention, KeyMask) {
  const int64_t Tq = 3, Tk = 4, D = 2;
  const auto qv = wobble(Tq * D), kv = wobble(Tk * D, 1.0f), vv = wobble(Tk * D, 2.0f);
  const std::vector<uint8_t> mask = {1, 0, 1, 0};
  Case c;
  const Tensor y = c.op(Op::Attention, {c.input("q", f32({Tq, D}, qv)), c.input("k", f32({Tk, D}, kv)), c.input("v", f32({Tk, D}, vv)),
                                        c.input("mask", u8({Tk}, mask))}, heads(1, D));
  EXPECT_TRUE(all_close(y.to_f32(), manual_attention(qv, kv, vv, Tq, Tk, D, [&](int64_t, int64_t j) { return mask[j] != 0; }), 1e-6, 1e-5));
  // Masking removes the keys: the same as attending to keys 0 and 2 only.
  const std::vector<float> k2 = {kv[0], kv[1], kv[4], kv[5]}, v2 = {vv[0], vv[1], vv[4], vv[5]};
  EXPECT_TRUE(all_close(y.to_f32(), manual_attention(qv, k2, v2, Tq, 2, D), 1e-6, 1e-5));
}

TEST(ReferenceAttention, PerQueryMask) {
  const int64_t Tq = 3, Tk = 3, D = 2;
  const auto qv = wobble(Tq * D), kv = wobble(Tk * D, 1.0f), vv = wobble(Tk * D, 2.0f);
  const std::vector<uint8_t> mask = {1, 0, 0, 1, 1, 0, 1, 1, 1};  // causal
  Case c;
  const Tensor y = c.op(Op::Attention, {c.input("q", f32({Tq, D}, qv)), c.input("k", f32({Tk, D}, kv)), c.input("v", f32({Tk, D}, vv)),
                                        c.input("mask", u8({Tq, Tk}, mask))}, heads(1, D));
  EXPECT_TRUE(all_close(y.to_f32(), manual_attention(qv, kv, vv, Tq, Tk, D, [&](int64_t i, int64_t j) { return mask[i * Tk + j] != 0; }), 1e-6, 1e-5));
  // The first query sees only the first key: its output is that key's value.
  EXPECT_FLOAT_EQ(y.to_f32()[0], vv[0]);
  EXPECT_FLOAT_EQ(y.to_f32()[1], vv[1]);
}

TEST(ReferenceAttention, AllKeysMaskedGivesZeros) {
  const int64_t Tq = 2, Tk = 3, D = 2;
  Case c;
  const Tensor y = c.op(Op::Attention, {c.input("q", f32({Tq, D}, wobble(Tq * D))), c.input("k", f32({Tk, D}, wobble(Tk * D, 1.0f))),
                                        c.input("v", f32({Tk, D}, wobble(Tk * D, 2.0f))), c.input("mask", u8({Tq, Tk}, {0, 0, 0, 0, 1, 0}))},
                       heads(1, D));
  const auto out = y.to_f32();
  EXPECT_EQ(out[0], 0.0f);
  EXPECT_EQ(out[1], 0.0f);
  EXPECT_FLOAT_EQ(out[2], wobble(Tk * D, 2.0f)[2]);  // the second query sees key 1 alone
  Case k;
  const Tensor z = k.op(Op::Attention, {k.input("q", f32({Tq, D}, wobble(Tq * D))), k.input("k", f32({Tk, D}, wobble(Tk * D))),
                                        k.input("v", f32({Tk, D}, wobble(Tk * D))), k.input("mask", u8({Tk}, {0, 0, 0}))}, heads(1, D));
  EXPECT_EQ(z.to_f32(), std::vector<float>(Tq * D, 0.0f));
}

TEST(ReferenceAttention, HeadsAreIndependent) {
  const int64_t Tq = 2, Tk = 3, D = 2, H = 2, W = H * D;
  const auto qv = wobble(Tq * W), kv = wobble(Tk * W, 1.0f), vv = wobble(Tk * W, 2.0f);
  Case c;
  const Tensor y = c.op(Op::Attention, {c.input("q", f32({Tq, W}, qv)), c.input("k", f32({Tk, W}, kv)), c.input("v", f32({Tk, W}, vv))}, heads(H, D));
  auto head = [&](const std::vector<float>& x, int64_t T, int64_t h) {
    std::vector<float> out;
    for (int64_t t = 0; t < T; ++t)
      for (int64_t d = 0; d < D; ++d) out.push_back(x[t * W + h * D + d]);
    return out;
  };
  for (int64_t h = 0; h < H; ++h) {
    const auto expected = manual_attention(head(qv, Tq, h), head(kv, Tk, h), head(vv, Tk, h), Tq, Tk, D);
    EXPECT_TRUE(all_close(head(y.to_f32(), Tq, h), expected, 1e-6, 1e-5)) << "head " << h;
  }
  // Changing head 1's inputs leaves head 0's output alone.
  auto q2 = qv;
  q2[D] += 5.0f;
  Case c2;
  const Tensor y2 = c2.op(Op::Attention, {c2.input("q", f32({Tq, W}, q2)), c2.input("k", f32({Tk, W}, kv)), c2.input("v", f32({Tk, W}, vv))}, heads(H, D));
  EXPECT_EQ(head(y2.to_f32(), Tq, 0), head(y.to_f32(), Tq, 0));
  EXPECT_NE(head(y2.to_f32(), Tq, 1), head(y.to_f32(), Tq, 1));
}

// ---- rope ----

TEST(ReferenceRope, RotatesPairsAsComplexNumbers) {
  const int64_t T = 3, H = 2, D = 4, half = D / 2, W = H * D;
  const auto xv = wobble(T * W);
  std::vector<float> cs(T * half), sn(T * half);
  std::vector<double> angle(T * half);
  for (int64_t t = 0; t < T; ++t)
    for (int64_t j = 0; j < half; ++j) {
      angle[t * half + j] = 0.7 * double(t) + 0.3 * double(j) + 0.1;
      cs[t * half + j] = float(std::cos(angle[t * half + j]));
      sn[t * half + j] = float(std::sin(angle[t * half + j]));
    }
  Case c;
  const Tensor y = c.op(Op::Rope, {c.input("x", f32({T, W}, xv)), c.input("cos", f32({T, half}, cs)), c.input("sin", f32({T, half}, sn))},
                        Attrs().set("heads", double(H)));
  std::vector<float> expected(xv.size());
  for (int64_t t = 0; t < T; ++t)
    for (int64_t h = 0; h < H; ++h)
      for (int64_t j = 0; j < half; ++j) {
        const int64_t i = t * W + h * D + 2 * j;
        const std::complex<double> z(xv[i], xv[i + 1]), r(cs[t * half + j], sn[t * half + j]);
        const std::complex<double> out = z * r;
        expected[i] = float(out.real());
        expected[i + 1] = float(out.imag());
      }
  EXPECT_TRUE(all_close(y.to_f32(), expected, 1e-7, 1e-6));
  // A rotation keeps every pair's norm.
  const auto out = y.to_f32();
  for (size_t i = 0; i < out.size(); i += 2)
    EXPECT_NEAR(std::hypot(out[i], out[i + 1]), std::hypot(xv[i], xv[i + 1]), 1e-6) << i;
}

TEST(ReferenceRope, QuarterTurn) {
  Case c;
  // cos 0, sin 1: (re, im) -> (-im, re).
  const Tensor y = c.op(Op::Rope, {c.input("x", f32({1, 4}, {1, 2, 3, 4})), c.input("cos", f32({1, 2}, {0, 1})), c.input("sin", f32({1, 2}, {1, 0}))},
                        Attrs().set("heads", 1.0));
  EXPECT_EQ(y.to_f32(), (std::vector<float>{-2, 1, 3, 4}));
}

// ---- layout ops ----

TEST(ReferenceLayout, ConcatAxis0) {
  Case c;
  const Tensor y = c.op(Op::Concat, {c.input("a", f32({1, 2}, {1, 2})), c.input("b", f32({2, 2}, {3, 4, 5, 6}))}, Attrs().set("axis", 0));
  EXPECT_EQ(y.shape(), (Shape{3, 2}));
  EXPECT_EQ(y.to_f32(), (std::vector<float>{1, 2, 3, 4, 5, 6}));
}

TEST(ReferenceLayout, ConcatAxis1) {
  Case c;
  const ValueId a = c.input("a", f32({2, 1}, {1, 2}));
  const ValueId b = c.input("b", f32({2, 2}, {3, 4, 5, 6}));
  const Tensor y = c.op(Op::Concat, {a, b, a}, Attrs().set("axis", 1));
  EXPECT_EQ(y.shape(), (Shape{2, 4}));
  EXPECT_EQ(y.to_f32(), (std::vector<float>{1, 3, 4, 1, 2, 5, 6, 2}));
}

TEST(ReferenceLayout, ConcatNegativeAxisOfRank3) {
  Case c;
  const Tensor y = c.op(Op::Concat, {c.input("a", f32({2, 1, 1}, {1, 2})), c.input("b", f32({2, 1, 2}, {3, 4, 5, 6}))}, Attrs().set("axis", -1));
  EXPECT_EQ(y.shape(), (Shape{2, 1, 3}));
  EXPECT_EQ(y.to_f32(), (std::vector<float>{1, 3, 4, 2, 5, 6}));
}

TEST(ReferenceLayout, Slice) {
  const std::vector<float> x = iota(12);  // [3, 4]
  Case rows;
  EXPECT_EQ(rows.op(Op::Slice, {rows.input("x", f32({3, 4}, x))}, Attrs().set("axis", 0).set("start", 1).set("length", 2)).to_f32(),
            (std::vector<float>{4, 5, 6, 7, 8, 9, 10, 11}));
  Case cols;
  const Tensor y = cols.op(Op::Slice, {cols.input("x", f32({3, 4}, x))}, Attrs().set("axis", 1).set("start", 2).set("length", 2));
  EXPECT_EQ(y.shape(), (Shape{3, 2}));
  EXPECT_EQ(y.to_f32(), (std::vector<float>{2, 3, 6, 7, 10, 11}));
}

TEST(ReferenceLayout, Reshape) {
  Case c;
  const Tensor y = c.op(Op::Reshape, {c.input("x", f32({2, 3}, iota(6)))}, Attrs().set("shape", Shape{3, 1, 2}));
  EXPECT_EQ(y.shape(), (Shape{3, 1, 2}));
  EXPECT_EQ(y.to_f32(), iota(6));
}

// ---- sinusoid ----

TEST(ReferenceSinusoid, CosFirstWithTimestepScale) {
  const double t = 0.25, scale = 1000.0;
  Case c;
  const Tensor y = c.op(Op::Sinusoid, {c.input("t", f32({1}, {float(t)}))}, Attrs().set("dim", 6.0).set("scale", scale));
  ASSERT_EQ(y.shape(), (Shape{6}));
  std::vector<float> expected(6);
  for (int i = 0; i < 3; ++i) {
    const double f = std::pow(10000.0, -double(i) / 3.0);
    expected[i] = float(std::cos(t * scale * f));
    expected[3 + i] = float(std::sin(t * scale * f));
  }
  EXPECT_TRUE(all_close(y.to_f32(), expected, 1e-6, 1e-5));
  // t = 0: cos half ones, sin half zeros.
  Case z;
  EXPECT_EQ(z.op(Op::Sinusoid, {z.input("t", f32({1}, {0}))}, Attrs().set("dim", 4.0).set("scale", scale)).to_f32(), (std::vector<float>{1, 1, 0, 0}));
  // The first frequency is 1: element 0 is cos(1000 t) (250 rad here).
  EXPECT_NEAR(y.to_f32()[0], std::cos(250.0), 1e-6);
}

// ---- patchify ----

// Patchify + Linear(rank-5 weight) is a Conv3d with kernel = stride, with tokens in (f, h, w) order.
TEST(ReferencePatchify, EqualsConv3dWithKernelEqualStride) {
  const int64_t C = 2, F = 2, H = 4, W = 6, N = 3;
  const int64_t pf = 1, ph = 2, pw = 3;
  const int64_t gf = F / pf, gh = H / ph, gw = W / pw;
  const auto xv = wobble(C * F * H * W), wv = wobble(N * C * pf * ph * pw, 0.5f);
  const std::vector<float> bv = {0.5f, -0.25f, 0.125f};
  Case c;
  const ValueId x = c.input("x", f32({C, F, H, W}, xv));
  const ValueId p = c.node(Op::Patchify, "patches", {x}, Attrs().set("patch", Shape{pf, ph, pw}));
  const ValueId y = c.node(Op::Linear, "conv", {p, c.weight("w", f32({N, C, pf, ph, pw}, wv)), c.weight("b", f32({N}, bv))});
  const Tensor out = c.run(y);
  ASSERT_EQ(out.shape(), (Shape{gf * gh * gw, N}));

  // Conv3d by explicit loops: out[n, of, oh, ow] = b[n] + sum w[n, c, a, i, j] x[c, of pf + a, oh ph + i, ow pw + j].
  std::vector<float> expected(size_t(gf * gh * gw * N));
  for (int64_t n = 0; n < N; ++n)
    for (int64_t of = 0; of < gf; ++of)
      for (int64_t oh = 0; oh < gh; ++oh)
        for (int64_t ow = 0; ow < gw; ++ow) {
          double acc = bv[n];
          for (int64_t ci = 0; ci < C; ++ci)
            for (int64_t a = 0; a < pf; ++a)
              for (int64_t i = 0; i < ph; ++i)
                for (int64_t j = 0; j < pw; ++j)
                  acc += double(wv[(((n * C + ci) * pf + a) * ph + i) * pw + j]) *
                         double(xv[((ci * F + of * pf + a) * H + oh * ph + i) * W + ow * pw + j]);
          const int64_t token = (of * gh + oh) * gw + ow;  // flatten(2) of [N, F', H', W'], transposed
          expected[token * N + n] = float(acc);
        }
  EXPECT_TRUE(all_close(out.to_f32(), expected, 1e-6, 1e-5));
}

TEST(ReferencePatchify, TemporalPatchAndFeatureOrder) {
  // x [1, 2, 2, 2] with patch [2, 1, 2]: tokens (h) 0..1, features (kf, kw) in order.
  Case c;
  const Tensor y = c.op(Op::Patchify, {c.input("x", f32({1, 2, 2, 2}, iota(8)))}, Attrs().set("patch", Shape{2, 1, 2}));
  ASSERT_EQ(y.shape(), (Shape{2, 4}));
  // x[0, f, h, w] = 4 f + 2 h + w; token h: [x(0,h,0), x(0,h,1), x(1,h,0), x(1,h,1)].
  EXPECT_EQ(y.to_f32(), (std::vector<float>{0, 1, 4, 5, 2, 3, 6, 7}));
}

// ---- reductions ----

TEST(ReferenceReduce, MeanAndRms) {
  const std::vector<float> x = {1, -2, 3, 4, 5, -6};  // [2, 3]
  auto reduce = [&](Op op, int axis) {
    Case c;
    return c.op(op, {c.input("x", f32({2, 3}, x))}, Attrs().set("axis", double(axis)));
  };
  EXPECT_TRUE(all_close(reduce(Op::ReduceMean, 0).to_f32(), {2.5f, 1.5f, -1.5f}, 1e-7, 1e-6));
  EXPECT_TRUE(all_close(reduce(Op::ReduceMean, 1).to_f32(), {2.0f / 3, 1.0f}, 1e-7, 1e-6));
  EXPECT_TRUE(all_close(reduce(Op::ReduceRms, 0).to_f32(), {float(std::sqrt(17 / 2.0)), float(std::sqrt(29 / 2.0)), float(std::sqrt(45 / 2.0))}, 1e-7, 1e-6));
  EXPECT_TRUE(all_close(reduce(Op::ReduceRms, -1).to_f32(), {float(std::sqrt(14 / 3.0)), float(std::sqrt(77 / 3.0))}, 1e-7, 1e-6));
  EXPECT_EQ(reduce(Op::ReduceMean, 0).shape(), (Shape{3}));
  EXPECT_EQ(reduce(Op::ReduceRms, 1).shape(), (Shape{2}));
}

TEST(ReferenceReduce, MaskedMean) {
  const std::vector<float> x = {1, 2, 10, 20, 100, 200};  // [3, 2]
  auto masked = [&](const std::vector<uint8_t>& mask) {
    Case c;
    return c.op(Op::MaskedMean, {c.input("x", f32({3, 2}, x)), c.input("mask", u8({3}, mask))}).to_f32();
  };
  EXPECT_EQ(masked({1, 0, 1}), (std::vector<float>{50.5f, 101}));
  EXPECT_EQ(masked({0, 7, 0}), (std::vector<float>{10, 20}));  // any nonzero byte counts
  EXPECT_EQ(masked({1, 1, 1}), (std::vector<float>{37, 74}));
  EXPECT_EQ(masked({0, 0, 0}), (std::vector<float>{0, 0}));  // empty mask: zeros, not NaN
}

// ---- NaN propagation ----

TEST(ReferenceNaN, LinearPropagates) {
  Case c;
  const Tensor y = c.op(Op::Linear, {c.input("x", f32({2, 2}, {1, kNaN, 3, 4})), c.weight("w", f32({2, 2}, {1, 0, 0, 1}))});
  const auto out = y.to_f32();
  EXPECT_TRUE(std::isnan(out[0]));
  EXPECT_TRUE(std::isnan(out[1]));  // 0 * NaN is NaN
  EXPECT_EQ(out[2], 3.0f);
  EXPECT_EQ(out[3], 4.0f);
}

TEST(ReferenceNaN, AttentionPropagates) {
  const int64_t Tq = 2, Tk = 3, D = 2;
  auto attend = [&](std::vector<float> q, std::vector<float> k, std::vector<float> v) {
    Case c;
    return c.op(Op::Attention, {c.input("q", f32({Tq, D}, q)), c.input("k", f32({Tk, D}, k)), c.input("v", f32({Tk, D}, v))}, heads(1, D)).to_f32();
  };
  const auto q = wobble(Tq * D), k = wobble(Tk * D, 1.0f), v = wobble(Tk * D, 2.0f);
  auto with_nan = [](std::vector<float> x, size_t i) {
    x[i] = kNaN;
    return x;
  };
  // NaN in a query: that query's row is NaN, the other query's is not.
  auto out = attend(with_nan(q, 0), k, v);
  EXPECT_TRUE(std::isnan(out[0]) && std::isnan(out[1])) << out[0] << " " << out[1];
  EXPECT_FALSE(std::isnan(out[2]) || std::isnan(out[3]));
  // NaN in a key: every query's scores include it.
  out = attend(q, with_nan(k, 2), v);
  for (float o : out) EXPECT_TRUE(std::isnan(o)) << o;
  // NaN in a value: every output of that value's column.
  out = attend(q, k, with_nan(v, 1));
  EXPECT_FALSE(std::isnan(out[0]));
  EXPECT_TRUE(std::isnan(out[1]));
  EXPECT_TRUE(std::isnan(out[3]));
}

TEST(ReferenceNaN, MaskedOutNaNKeyDoesNotLeak) {
  // A NaN in a key that the mask removes must not reach the output (as with -inf masking upstream).
  Case c;
  const Tensor y = c.op(Op::Attention, {c.input("q", f32({1, 2}, {1, 0})), c.input("k", f32({2, 2}, {1, 0, kNaN, 0})),
                                        c.input("v", f32({2, 2}, {1, 2, 3, 4})), c.input("mask", u8({2}, {1, 0}))}, heads(1, 2));
  EXPECT_EQ(y.to_f32(), (std::vector<float>{1, 2}));
}

// ---- bindings ----

class ReferenceBinding : public ::testing::Test {
 protected:
  ReferenceBinding() {
    const ValueId x = g.add_input("x", DType::F32, {2, 3});
    const ValueId m = g.add_input("m", DType::U8, {2});
    const ValueId w = g.add_weight("proj.weight", {4, 3});
    g.add_output("y", g.add_node(Op::MaskedMean, "pooled", {g.add_node(Op::Linear, "proj", {x, w}), m}));
    inputs = {{"x", f32({2, 3}, iota(6))}, {"m", u8({2}, {1, 1})}};
    weights = {{"proj.weight", f32({4, 3}, iota(12))}};
  }
  Graph g{"bindings"};
  TensorMap inputs, weights;
};

TEST_F(ReferenceBinding, ValidBindingsRun) {
  const TensorMap out = run_reference(g, weights, inputs);
  ASSERT_EQ(out.size(), 1u);
  EXPECT_EQ(out.at("y").shape(), (Shape{4}));
}

TEST_F(ReferenceBinding, MissingWeight) {
  weights.clear();
  EXPECT_TRUE(throws_with([&] { run_reference(g, weights, inputs); }, {"bindings", "weight", "'proj.weight'", "not bound"}));
}

TEST_F(ReferenceBinding, WrongWeightShape) {
  weights["proj.weight"] = f32({3, 4}, iota(12));
  EXPECT_TRUE(throws_with([&] { run_reference(g, weights, inputs); }, {"bindings", "'proj.weight'", "[3, 4]", "expected [4, 3]"}));
}

TEST_F(ReferenceBinding, MissingInput) {
  inputs.erase("m");
  EXPECT_TRUE(throws_with([&] { run_reference(g, weights, inputs); }, {"bindings", "input", "'m'", "not bound"}));
}

TEST_F(ReferenceBinding, WrongInputShape) {
  inputs["x"] = f32({3, 2}, iota(6));
  EXPECT_TRUE(throws_with([&] { run_reference(g, weights, inputs); }, {"bindings", "'x'", "[3, 2]", "expected [2, 3]"}));
}

TEST_F(ReferenceBinding, WrongInputDtype) {
  inputs["m"] = f32({2}, {1, 1});
  EXPECT_TRUE(throws_with([&] { run_reference(g, weights, inputs); }, {"bindings", "'m'", "F32", "expected U8"}));
  inputs["m"] = u8({2}, {1, 1});
  inputs["x"] = u8({2, 3}, {1, 2, 3, 4, 5, 6});
  EXPECT_TRUE(throws_with([&] { run_reference(g, weights, inputs); }, {"bindings", "'x'", "U8", "expected F32"}));
}

TEST_F(ReferenceBinding, WeightsMayBeAnyFloatDtype) {
  Tensor bf16 = Tensor::zeros(DType::BF16, {4, 3});
  const auto values = iota(12);
  for (size_t i = 0; i < values.size(); ++i) bf16.mutable_data_as<uint16_t>()[i] = f32_to_bf16(values[i]);  // exact: small integers
  const TensorMap reference = run_reference(g, weights, inputs);
  weights["proj.weight"] = bf16;
  EXPECT_EQ(run_reference(g, weights, inputs).at("y").to_f32(), reference.at("y").to_f32());
}

TEST_F(ReferenceBinding, ExtraBindingsAreIgnored) {
  inputs["unused"] = f32({1}, {0});
  weights["unused.weight"] = f32({1}, {0});
  EXPECT_NO_THROW(run_reference(g, weights, inputs));
}

}  // namespace
}  // namespace wam
