#include "engine/reference_executor.h"

#include <algorithm>
#include <cmath>
#include <limits>
#include <vector>

#include "base/error.h"

namespace wam {
namespace {

// Row-major strides of `shape` aligned to `rank` trailing dims, 0 where the dim broadcasts.
std::vector<int64_t> broadcast_strides(const Shape& shape, const Shape& out) {
  std::vector<int64_t> strides(out.size(), 0);
  int64_t stride = 1;
  for (size_t i = 0; i < shape.size(); ++i) {
    const size_t d = shape.size() - 1 - i;
    const size_t o = out.size() - 1 - i;
    strides[o] = shape[d] == 1 ? 0 : stride;
    stride *= shape[d];
  }
  return strides;
}

struct Buffer {
  Shape shape;
  std::vector<float> f;        // float values
  std::vector<uint8_t> bytes;  // U8 values (masks)
};

class Interpreter {
 public:
  Interpreter(const Graph& g, const TensorMap& weights, const TensorMap& inputs) : g_(g), buf_(g.values().size()) {
    for (ValueId id = 0; id < static_cast<ValueId>(g.values().size()); ++id) {
      const Value& v = g.value(id);
      if (v.role == Role::Weight) bind(id, lookup(weights, v, "weight"), false);
      if (v.role == Role::Input) bind(id, lookup(inputs, v, "input"), true);
      if (v.role == Role::Constant) bind(id, v.data, true);
    }
  }

  TensorMap run() {
    for (const Node& node : g_.nodes()) {
      with_context(cat(g_.name(), ": node '", node.name, "' (", op_name(node.op), ")"), [&] { eval(node); });
    }
    TensorMap out;
    for (const auto& [name, id] : g_.outputs()) {
      if (g_.value(id).dtype != DType::U8) {
        out[name] = Tensor::from_f32(buf_[id].shape, buf_[id].f);
        continue;
      }
      Tensor t = Tensor::zeros(DType::U8, buf_[id].shape);  // a mask (a Concat of masks, folded)
      std::copy(buf_[id].bytes.begin(), buf_[id].bytes.end(), t.mutable_data_as<uint8_t>());
      out[name] = t;
    }
    return out;
  }

 private:
  const Tensor& lookup(const TensorMap& map, const Value& v, const char* kind) {
    auto it = map.find(v.name);
    if (it == map.end()) fail(g_.name(), ": ", kind, " '", v.name, "' is not bound");
    if (it->second.shape() != v.shape)
      fail(g_.name(), ": ", kind, " '", v.name, "' has shape ", shape_str(it->second.shape()), ", expected ", shape_str(v.shape));
    return it->second;
  }

  void bind(ValueId id, const Tensor& t, bool exact_dtype) {
    const Value& v = g_.value(id);
    if (exact_dtype && t.dtype() != v.dtype)
      fail(g_.name(), ": '", v.name, "' has dtype ", dtype_name(t.dtype()), ", expected ", dtype_name(v.dtype));
    Buffer& b = buf_[id];
    b.shape = t.shape();
    if (v.dtype == DType::U8) {
      const uint8_t* p = t.data_as<uint8_t>();
      b.bytes.assign(p, p + t.numel());
    } else {
      b.f = t.to_f32();
    }
  }

  const Buffer& in(const Node& n, size_t i) { return buf_[n.inputs[i]]; }
  Buffer& out(const Node& n) {
    Buffer& b = buf_[n.output];
    b.shape = g_.value(n.output).shape;
    b.f.assign(static_cast<size_t>(numel(b.shape)), 0.0f);
    return b;
  }

  template <class F>
  void unary(const Node& n, F f) {
    const Buffer& x = in(n, 0);
    Buffer& y = out(n);
    for (size_t i = 0; i < y.f.size(); ++i) y.f[i] = static_cast<float>(f(double(x.f[i])));
  }

  template <class F>
  void binary(const Node& n, F f) {
    const Buffer& a = in(n, 0);
    const Buffer& b = in(n, 1);
    Buffer& y = out(n);
    const auto sa = broadcast_strides(a.shape, y.shape);
    const auto sb = broadcast_strides(b.shape, y.shape);
    std::vector<int64_t> index(y.shape.size(), 0);
    for (size_t flat = 0; flat < y.f.size(); ++flat) {
      int64_t ia = 0, ib = 0;
      for (size_t d = 0; d < index.size(); ++d) {
        ia += index[d] * sa[d];
        ib += index[d] * sb[d];
      }
      y.f[flat] = static_cast<float>(f(double(a.f[ia]), double(b.f[ib])));
      for (size_t d = index.size(); d-- > 0;) {
        if (++index[d] < y.shape[d]) break;
        index[d] = 0;
      }
    }
  }

  // Product of dims before `axis`, the dim itself, and the product after it.
  static void split(const Shape& s, int64_t axis, int64_t& outer, int64_t& dim, int64_t& inner) {
    if (axis < 0) axis += static_cast<int64_t>(s.size());
    outer = 1, inner = 1, dim = s[axis];
    for (int64_t i = 0; i < axis; ++i) outer *= s[i];
    for (size_t i = size_t(axis) + 1; i < s.size(); ++i) inner *= s[i];
  }

  static double gelu_tanh(double x) { return 0.5 * x * (1.0 + std::tanh(std::sqrt(2.0 / M_PI) * (x + 0.044715 * x * x * x))); }

  // y[m, j] = epilogue(sum_k x[m, k] w[j, k] + b[j], flat index of y); trailing weight dims flatten into K.
  template <class Epilogue>
  static void linear(const Buffer& x, const Buffer& w, const Buffer* b, Buffer& y, Epilogue epilogue) {
    const int64_t N = w.shape[0];
    const int64_t K = static_cast<int64_t>(w.f.size()) / N;
    const int64_t rows = static_cast<int64_t>(x.f.size()) / K;
    for (int64_t m = 0; m < rows; ++m)
      for (int64_t j = 0; j < N; ++j) {
        double acc = b ? double(b->f[j]) : 0.0;
        for (int64_t k = 0; k < K; ++k) acc += double(x.f[m * K + k]) * double(w.f[j * K + k]);
        y.f[m * N + j] = static_cast<float>(epilogue(acc, m * N + j));
      }
  }

  // LayerNorm (centered) or RMSNorm over the last axis, then * mul + add when given.
  static void norm(const Buffer& x, bool centered, double eps, const Buffer* mul, const Buffer* add, Buffer& y) {
    const int64_t C = x.shape.back();
    const int64_t rows = static_cast<int64_t>(x.f.size()) / C;
    for (int64_t m = 0; m < rows; ++m) {
      const float* xr = &x.f[m * C];
      double mean = 0.0, sq = 0.0;
      if (centered) {
        for (int64_t c = 0; c < C; ++c) mean += xr[c];
        mean /= double(C);
      }
      for (int64_t c = 0; c < C; ++c) sq += (xr[c] - mean) * (xr[c] - mean);
      const double inv = 1.0 / std::sqrt(sq / double(C) + eps);
      for (int64_t c = 0; c < C; ++c) {
        double v = (xr[c] - mean) * inv;
        if (mul) v *= mul->f[c];
        if (add) v += add->f[c];
        y.f[m * C + c] = static_cast<float>(v);
      }
    }
  }

  // Rotates the (even, odd) pairs of every head of x [T, heads * 2 * half] by the angle tables [T, half].
  static void rope(const Buffer& x, const Buffer& cs, const Buffer& sn, int64_t heads, Buffer& y) {
    const int64_t T = x.shape[0], W = x.shape[1];
    const int64_t half = W / heads / 2;
    for (int64_t t = 0; t < T; ++t)
      for (int64_t h = 0; h < heads; ++h)
        for (int64_t j = 0; j < half; ++j) {
          const int64_t i = t * W + h * 2 * half + 2 * j;
          const double c = cs.f[t * half + j], s = sn.f[t * half + j];
          const double re = x.f[i], im = x.f[i + 1];
          y.f[i] = static_cast<float>(re * c - im * s);
          y.f[i + 1] = static_cast<float>(re * s + im * c);
        }
  }

  void eval(const Node& n) {
    const Attrs& a = n.attrs;
    switch (n.op) {
      case Op::Linear: linear(in(n, 0), in(n, 1), n.inputs.size() == 3 ? &in(n, 2) : nullptr, out(n), [](double v, int64_t) { return v; }); break;
      case Op::LinearGeluTanh: linear(in(n, 0), in(n, 1), &in(n, 2), out(n), [](double v, int64_t) { return gelu_tanh(v); }); break;
      case Op::LinearGatedResidual: {
        const Buffer& residual = in(n, 3);
        const Buffer& gate = in(n, 4);
        const int64_t N = in(n, 1).shape[0];
        linear(in(n, 0), in(n, 1), &in(n, 2), out(n), [&](double v, int64_t i) { return double(residual.f[i]) + double(gate.f[i % N]) * v; });
        break;
      }
      case Op::Add: binary(n, [](double x, double y) { return x + y; }); break;
      case Op::Sub: binary(n, [](double x, double y) { return x - y; }); break;
      case Op::Mul: binary(n, [](double x, double y) { return x * y; }); break;
      case Op::Affine: {
        const double alpha = a.scalar("alpha"), beta = a.scalar("beta");
        unary(n, [&](double x) { return alpha * x + beta; });
        break;
      }
      case Op::SiLU: unary(n, [](double x) { return x / (1.0 + std::exp(-x)); }); break;
      case Op::Sigmoid: unary(n, [](double x) { return 1.0 / (1.0 + std::exp(-x)); }); break;
      case Op::GeluTanh: unary(n, gelu_tanh); break;
      case Op::GeluErf: unary(n, [](double x) { return 0.5 * x * (1.0 + std::erf(x / std::sqrt(2.0))); }); break;
      case Op::LayerNorm: {
        const Buffer* w = n.inputs.size() >= 2 ? &in(n, 1) : nullptr;
        const Buffer* b = n.inputs.size() == 3 ? &in(n, 2) : nullptr;
        norm(in(n, 0), true, a.scalar("eps"), w, b, out(n));
        break;
      }
      case Op::RMSNorm: norm(in(n, 0), false, a.scalar("eps"), &in(n, 1), nullptr, out(n)); break;
      case Op::RMSNormSiLU: {
        Buffer& y = out(n);
        norm(in(n, 0), false, a.scalar("eps"), &in(n, 1), nullptr, y);
        for (float& v : y.f) v = static_cast<float>(double(v) / (1.0 + std::exp(-double(v))));
        break;
      }
      case Op::LayerNormScaleShift: norm(in(n, 0), true, a.scalar("eps"), &in(n, 1), &in(n, 2), out(n)); break;
      case Op::RMSNormRope: {
        Buffer normed;
        normed.shape = in(n, 0).shape;
        normed.f.assign(in(n, 0).f.size(), 0.0f);
        norm(in(n, 0), false, a.scalar("eps"), &in(n, 1), nullptr, normed);
        rope(normed, in(n, 2), in(n, 3), static_cast<int64_t>(a.scalar("heads")), out(n));
        break;
      }
      case Op::Attention: attention(n); break;
      case Op::Rope: rope(in(n, 0), in(n, 1), in(n, 2), static_cast<int64_t>(a.scalar("heads")), out(n)); break;
      case Op::Concat: {
        Buffer& y = out(n);
        const bool u8 = g_.value(n.output).dtype == DType::U8;  // masks
        if (u8) y.f.clear(), y.bytes.assign(size_t(numel(y.shape)), 0);
        int64_t outer, dim, inner;
        const int64_t axis = static_cast<int64_t>(a.scalar("axis"));
        split(y.shape, axis, outer, dim, inner);
        int64_t offset = 0;
        for (size_t i = 0; i < n.inputs.size(); ++i) {
          const Buffer& x = in(n, i);
          int64_t xo, xd, xi;
          split(x.shape, axis, xo, xd, xi);
          for (int64_t o = 0; o < outer; ++o)
            for (int64_t e = 0; e < xd * inner; ++e) {
              const int64_t to = (o * dim + offset) * inner + e, from = o * xd * inner + e;
              if (u8) y.bytes[size_t(to)] = x.bytes[size_t(from)];
              else y.f[size_t(to)] = x.f[size_t(from)];
            }
          offset += xd;
        }
        break;
      }
      case Op::Slice: {
        const Buffer& x = in(n, 0);
        Buffer& y = out(n);
        int64_t outer, dim, inner;
        split(x.shape, static_cast<int64_t>(a.scalar("axis")), outer, dim, inner);
        const int64_t start = static_cast<int64_t>(a.scalar("start"));
        const int64_t length = static_cast<int64_t>(a.scalar("length"));
        for (int64_t o = 0; o < outer; ++o)
          for (int64_t e = 0; e < length * inner; ++e) y.f[o * length * inner + e] = x.f[(o * dim + start) * inner + e];
        break;
      }
      case Op::Reshape: {
        const Buffer& x = in(n, 0);
        Buffer& y = out(n);
        y.f = x.f;
        break;
      }
      case Op::Sinusoid: {
        Buffer& y = out(n);
        const int64_t half = static_cast<int64_t>(a.scalar("dim")) / 2;
        const double t = in(n, 0).f[0] * a.scalar("scale");
        for (int64_t i = 0; i < half; ++i) {
          const double arg = t * std::pow(10000.0, -double(i) / double(half));
          y.f[i] = static_cast<float>(std::cos(arg));
          y.f[half + i] = static_cast<float>(std::sin(arg));
        }
        break;
      }
      case Op::Patchify: {
        const Buffer& x = in(n, 0);
        Buffer& y = out(n);
        const auto& p = a.list("patch");
        const int64_t C = x.shape[0], F = x.shape[1], H = x.shape[2], W = x.shape[3];
        const int64_t gf = F / p[0], gh = H / p[1], gw = W / p[2];
        const int64_t features = C * p[0] * p[1] * p[2];
        for (int64_t f = 0; f < gf; ++f)
          for (int64_t h = 0; h < gh; ++h)
            for (int64_t w = 0; w < gw; ++w) {
              const int64_t token = (f * gh + h) * gw + w;
              int64_t col = 0;
              for (int64_t c = 0; c < C; ++c)
                for (int64_t kf = 0; kf < p[0]; ++kf)
                  for (int64_t kh = 0; kh < p[1]; ++kh)
                    for (int64_t kw = 0; kw < p[2]; ++kw, ++col)
                      y.f[token * features + col] =
                          x.f[((c * F + f * p[0] + kf) * H + h * p[1] + kh) * W + w * p[2] + kw];
            }
        break;
      }
      case Op::ReduceMean:
      case Op::ReduceRms: {
        const Buffer& x = in(n, 0);
        Buffer& y = out(n);
        int64_t outer, dim, inner;
        split(x.shape, static_cast<int64_t>(a.scalar("axis")), outer, dim, inner);
        for (int64_t o = 0; o < outer; ++o)
          for (int64_t e = 0; e < inner; ++e) {
            double acc = 0.0;
            for (int64_t d = 0; d < dim; ++d) {
              const double v = x.f[(o * dim + d) * inner + e];
              acc += n.op == Op::ReduceMean ? v : v * v;
            }
            acc /= double(dim);
            y.f[o * inner + e] = static_cast<float>(n.op == Op::ReduceMean ? acc : std::sqrt(acc));
          }
        break;
      }
      case Op::MaskedMean: {
        const Buffer& x = in(n, 0);
        const Buffer& mask = in(n, 1);
        Buffer& y = out(n);
        const int64_t T = x.shape[0], C = x.shape[1];
        int64_t count = 0;
        for (int64_t t = 0; t < T; ++t) count += mask.bytes[t] != 0;
        for (int64_t c = 0; c < C; ++c) {
          double acc = 0.0;
          for (int64_t t = 0; t < T; ++t)
            if (mask.bytes[t]) acc += x.f[t * C + c];
          y.f[c] = count ? static_cast<float>(acc / double(count)) : 0.0f;
        }
        break;
      }
      case Op::Conv2d:
      case Op::Conv2dResidual: {
        const Buffer& x = in(n, 0);
        const Buffer& w = in(n, 1);
        const Buffer* b = n.inputs.size() >= 3 ? &in(n, 2) : nullptr;
        const Buffer* residual = n.op == Op::Conv2dResidual ? &in(n, 3) : nullptr;
        Buffer& y = out(n);
        const int64_t H = x.shape[0], W = x.shape[1], Ci = x.shape[2];
        const int64_t Co = w.shape[0], kh = w.shape[1], kw = w.shape[2];
        const int64_t Ho = y.shape[0], Wo = y.shape[1];
        const int64_t stride = static_cast<int64_t>(a.scalar("stride"));
        const auto& pad = a.list("pad");
        for (int64_t oy = 0; oy < Ho; ++oy)
          for (int64_t ox = 0; ox < Wo; ++ox)
            for (int64_t o = 0; o < Co; ++o) {
              double acc = b ? double(b->f[o]) : 0.0;
              for (int64_t dy = 0; dy < kh; ++dy) {
                const int64_t iy = oy * stride - pad[0] + dy;
                if (iy < 0 || iy >= H) continue;  // zero padding
                for (int64_t dx = 0; dx < kw; ++dx) {
                  const int64_t ix = ox * stride - pad[1] + dx;
                  if (ix < 0 || ix >= W) continue;
                  const float* xp = &x.f[(iy * W + ix) * Ci];
                  const float* wp = &w.f[((o * kh + dy) * kw + dx) * Ci];
                  for (int64_t c = 0; c < Ci; ++c) acc += double(xp[c]) * double(wp[c]);
                }
              }
              const int64_t at = (oy * Wo + ox) * Co + o;
              y.f[at] = static_cast<float>(residual ? double(residual->f[at]) + double(static_cast<float>(acc)) : acc);
            }
        break;
      }
      case Op::AvgPool2d: {
        const Buffer& x = in(n, 0);
        Buffer& y = out(n);
        const int64_t k = static_cast<int64_t>(a.scalar("kernel"));
        const int64_t W = x.shape[1], C = x.shape[2], Ho = y.shape[0], Wo = y.shape[1];
        for (int64_t oy = 0; oy < Ho; ++oy)
          for (int64_t ox = 0; ox < Wo; ++ox)
            for (int64_t c = 0; c < C; ++c) {
              double acc = 0.0;
              for (int64_t dy = 0; dy < k; ++dy)
                for (int64_t dx = 0; dx < k; ++dx) acc += x.f[((oy * k + dy) * W + ox * k + dx) * C + c];
              y.f[(oy * Wo + ox) * C + c] = static_cast<float>(acc / double(k * k));
            }
        break;
      }
      case Op::Transpose: {
        const Buffer& x = in(n, 0);
        Buffer& y = out(n);
        const auto& perm = a.list("perm");
        std::vector<int64_t> x_strides(x.shape.size(), 1);
        for (size_t d = x.shape.size(); d-- > 1;) x_strides[d - 1] = x_strides[d] * x.shape[d];
        std::vector<int64_t> index(y.shape.size(), 0);
        for (size_t flat = 0; flat < y.f.size(); ++flat) {
          int64_t source = 0;
          for (size_t d = 0; d < index.size(); ++d) source += index[d] * x_strides[size_t(perm[d])];
          y.f[flat] = x.f[size_t(source)];
          for (size_t d = index.size(); d-- > 0;) {
            if (++index[d] < y.shape[d]) break;
            index[d] = 0;
          }
        }
        break;
      }
    }
  }

  void attention(const Node& n) {
    const Buffer& q = in(n, 0);
    const Buffer& k = in(n, 1);
    const Buffer& v = in(n, 2);
    const Buffer* mask = n.inputs.size() == 4 ? &in(n, 3) : nullptr;
    Buffer& y = out(n);
    const int64_t heads = static_cast<int64_t>(n.attrs.scalar("heads"));
    const int64_t D = static_cast<int64_t>(n.attrs.scalar("head_dim"));
    const int64_t Tq = q.shape[0], Tk = k.shape[0], W = heads * D;
    const bool per_query = mask && mask->shape.size() == 2;
    const double scale = 1.0 / std::sqrt(double(D));
    std::vector<double> scores(static_cast<size_t>(Tk));
    for (int64_t h = 0; h < heads; ++h)
      for (int64_t i = 0; i < Tq; ++i) {
        double top = -std::numeric_limits<double>::infinity();
        int64_t visible = 0;
        for (int64_t j = 0; j < Tk; ++j) {
          const bool allowed = !mask || mask->bytes[per_query ? i * Tk + j : j] != 0;
          if (!allowed) {
            scores[j] = -std::numeric_limits<double>::infinity();
            continue;
          }
          ++visible;
          double dot = 0.0;
          for (int64_t d = 0; d < D; ++d) dot += double(q.f[i * W + h * D + d]) * double(k.f[j * W + h * D + d]);
          scores[j] = dot * scale;
          top = std::max(top, scores[j]);
        }
        // A query whose keys are all masked gets zeros (no NaN), as a defined, documented result. The mask decides
        // that, not the sum: `total > 0.0` used to turn a NaN score (NaN in q or k) into zeros instead of NaN.
        double total = 0.0;
        for (int64_t j = 0; j < Tk; ++j) {
          scores[j] = std::isinf(scores[j]) && scores[j] < 0 ? 0.0 : std::exp(scores[j] - top);
          total += scores[j];
        }
        for (int64_t d = 0; d < D; ++d) {
          double acc = 0.0;
          for (int64_t j = 0; j < Tk; ++j) acc += scores[j] * double(v.f[j * W + h * D + d]);
          y.f[i * W + h * D + d] = visible > 0 ? static_cast<float>(acc / total) : 0.0f;
        }
      }
  }

  const Graph& g_;
  std::vector<Buffer> buf_;
};

}  // namespace

TensorMap run_reference(const Graph& graph, const TensorMap& weights, const TensorMap& inputs) {
  return Interpreter(graph, weights, inputs).run();
}

}  // namespace wam
