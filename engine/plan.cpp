#include "engine/plan.h"

#include <algorithm>
#include <array>
#include <cmath>
#include <cstring>

#include "base/error.h"
#include "engine/profiler.h"
#include "graph/passes/memory_plan.h"

namespace wam {

int64_t node_flops(const Graph& g, const Node& n) {
  const Value& out = g.value(n.output);
  switch (n.op) {
    case Op::Linear:
    case Op::LinearGeluTanh:
    case Op::LinearGatedResidual: {
      const Shape& w = g.value(n.inputs[1]).shape;
      return 2 * (numel(out.shape) / w[0]) * w[0] * (numel(w) / w[0]);
    }
    case Op::Conv2d:
    case Op::Conv2dResidual: {  // every output element: one multiply-add per weight of its filter (padding included)
      const Shape& w = g.value(n.inputs[1]).shape;
      return 2 * numel(out.shape) * (numel(w) / w[0]);
    }
    case Op::Attention: {
      const int64_t tq = g.value(n.inputs[0]).shape[0], tk = g.value(n.inputs[1]).shape[0];
      return 4 * tq * tk * g.value(n.inputs[0]).shape[1];
    }
    default:
      return numel(out.shape);
  }
}

int64_t graph_flops(const Graph& g) {
  int64_t total = 0;
  for (const Node& n : g.nodes()) total += node_flops(g, n);
  return total;
}

const Tensor& WeightStorePacked::packed(const std::string& name) {
  if (auto it = packed_.find(name); it != packed_.end()) return it->second;
  if (prepacked_)
    if (auto it = prepacked_->find(name); it != prepacked_->end()) {
      if (it->second.dtype() != dtype_) fail("packed weight '", name, "' is ", dtype_name(it->second.dtype()), ", expected ", dtype_name(dtype_));
      return packed_[name] = it->second;
    }
  auto w = weights_.find(name);
  if (w == weights_.end()) fail("weight '", name, "' is not in the model");
  const Tensor& t = w->second;
  const int64_t n = t.dim(0), k = t.numel() / n;
  const std::vector<float> values = t.to_f32();
  Tensor out;
  if (dtype_ == DType::BF16) {
    out = Tensor::zeros(DType::BF16, {int64_t(kernels::packed_bf16_elements(n, k))});
    kernels::pack_bf16(values.data(), n, k, out.mutable_data_as<uint16_t>());
  } else {
    out = Tensor::zeros(DType::F32, {int64_t(kernels::packed_f32_elements(n, k))});
    kernels::pack_f32(values.data(), n, k, out.mutable_data_as<float>());
  }
  return packed_[name] = out;
}

const Tensor& WeightStorePacked::plain(const std::string& name) {
  if (auto it = plain_.find(name); it != plain_.end()) return it->second;
  auto w = weights_.find(name);
  if (w == weights_.end()) fail("weight '", name, "' is not in the model");
  const Tensor& t = w->second;
  return plain_[name] = t.dtype() == DType::F32 ? t : Tensor::from_f32(t.shape(), t.to_f32());
}

// Where an operand is: in the arena (activations, inputs) or fixed memory (weights, constants).
struct Operand {
  bool in_arena = true;
  int external = -1;  // index into run()'s externals
  size_t offset = 0;
  const void* data = nullptr;
  Shape shape;
  DType dtype = DType::F32;
};

struct Plan::Step {
  Op op;
  std::string name;   // the node's, for the profiler (the Plan owns it, so its c_str() outlives the events)
  int64_t flops = 0;  // node_flops
  Attrs attrs;
  std::vector<Operand> in;
  Operand out;
  const Tensor* packed = nullptr;  // the GEMM weight
  int64_t m = 0, n = 0, k = 0;
  // A Linear stored straight into the slices of its columns that read it (see slice_readers): columns
  // [start, start + length) of the product go to `out`, rows of `length`. Empty: the whole product to `out`.
  struct Segment {
    int64_t start = 0, length = 0;
    Operand out;
  };
  std::vector<Segment> segments;
  // An Attention over keys and values in two parts (see joint_parts): in[1] and in[2] are their first
  // parts, tail their second parts.
  std::vector<Operand> tail;
  std::vector<int64_t> stride_a, stride_b;  // broadcasting binary ops: input strides per output dim
};

Plan::~Plan() = default;

namespace {

// Elementwise work is split across the pool in units of this many floats (32 KiB): a residual add of 32 or
// more tokens of width 1024 splits, the [6, 1024] modulation adds run on the calling thread.
constexpr int64_t kElementwiseGrain = 8192;

template <class T = float>
T* at(std::byte* arena, const Operand& o) {
  return reinterpret_cast<T*>(arena + o.offset);
}
thread_local const void* const* current_externals = nullptr;  // of the run() in progress on this thread

template <class T = float>
const T* read(std::byte* arena, const Operand& o) {
  if (o.external >= 0) return static_cast<const T*>(current_externals[o.external]);
  return o.in_arena ? reinterpret_cast<const T*>(arena + o.offset) : static_cast<const T*>(o.data);
}

std::vector<int64_t> broadcast_strides(const Shape& shape, const Shape& out) {
  std::vector<int64_t> strides(out.size(), 0);
  int64_t stride = 1;
  for (size_t i = 0; i < shape.size(); ++i) {
    const size_t d = shape.size() - 1 - i, o = out.size() - 1 - i;
    strides[o] = shape[d] == 1 ? 0 : stride;
    stride *= shape[d];
  }
  return strides;
}

void split(const Shape& s, int64_t axis, int64_t& outer, int64_t& dim, int64_t& inner) {
  if (axis < 0) axis += int64_t(s.size());
  outer = 1, inner = 1, dim = s[axis];
  for (int64_t i = 0; i < axis; ++i) outer *= s[i];
  for (size_t i = size_t(axis) + 1; i < s.size(); ++i) inner *= s[i];
}

bool elementwise_in_place(Op op) {
  switch (op) {
    case Op::Add: case Op::Sub: case Op::Mul: case Op::Affine: case Op::SiLU: case Op::GeluTanh: case Op::GeluErf:
    case Op::Sigmoid: case Op::LayerNorm: case Op::RMSNorm: case Op::RMSNormSiLU: case Op::LayerNormScaleShift: case Op::Rope:
    case Op::RMSNormRope:
      return true;
    default:
      return false;
  }
}

// The Slice nodes that read node `i`'s output, when `i` is a Linear whose every reader is a Slice of its last
// axis starting at a panel boundary (the compiler's merged q/k/v and cross-attention K/V projections), and the
// output is not a graph output: the GEMM then stores each slice's columns into that slice's buffer, and
// neither the merged product nor the copies exist. Otherwise empty.
std::vector<int> slice_readers(const Graph& g, const std::vector<std::vector<int>>& readers, const std::vector<bool>& is_output,
                               int i) {
  const Node& n = g.nodes()[size_t(i)];
  if (n.op != Op::Linear || is_output[n.output] || readers[n.output].empty()) return {};
  const Shape& shape = g.value(n.output).shape;
  for (int r : readers[n.output]) {
    const Node& slice = g.nodes()[size_t(r)];
    if (slice.op != Op::Slice) return {};
    const int64_t axis = int64_t(slice.attrs.scalar("axis"));
    if (axis != int64_t(shape.size()) - 1 && axis != -1) return {};
    if (int64_t(slice.attrs.scalar("start")) % kernels::kPanel != 0) return {};
  }
  return readers[n.output];
}

// The Concat nodes that make node `i`'s keys and values, when `i` is an Attention whose k and v are each a
// Concat of two parts along the token axis that nothing else reads, with parts that meet at the same row
// (the action tokens' joint attention over the cached video keys and their own): the kernel then reads the
// parts in place (AttentionArgs::k_tail) and the Concats neither copy nor have a buffer. Otherwise empty.
std::vector<int> joint_parts(const Graph& g, const std::vector<std::vector<int>>& readers, const std::vector<bool>& is_output,
                             int i) {
  const Node& n = g.nodes()[size_t(i)];
  if (n.op != Op::Attention) return {};
  std::vector<int> concats;
  for (int input : {1, 2}) {
    const ValueId id = n.inputs[size_t(input)];
    const int c = g.value(id).producer;
    if (c < 0 || is_output[id] || readers[id] != std::vector<int>{i}) return {};
    const Node& concat = g.nodes()[size_t(c)];
    if (concat.op != Op::Concat || concat.inputs.size() != 2 || int64_t(concat.attrs.scalar("axis")) != 0) return {};
    concats.push_back(c);
  }
  const auto head_rows = [&](int c) { return g.value(g.nodes()[size_t(c)].inputs[0]).shape[0]; };
  if (head_rows(concats[0]) != head_rows(concats[1])) return {};
  return concats;
}

// The profiler's op event of step `s` over [begin, end].
ProfileEvent op_event(const Plan::Step& s, const std::string& plan, int64_t begin, int64_t end) {
  ProfileEvent e;
  e.kind = ProfileKind::op;
  e.name = s.name.c_str();
  e.detail = op_name(s.op).data();  // op_name views a string literal, so it is null-terminated
  e.plan = plan.c_str();
  e.begin_ns = begin, e.end_ns = end;
  e.flops = s.flops;
  return e;
}

// pool.parallel_for_aligned, and with a profiler, when the work really splits, the chunks pool workers ran
// recorded on their tracks. The caller's chunks are inside its op event already; not timing them keeps two
// clock reads per chunk off the caller's path.
template <class F>
void parallel(ThreadPool& pool, Profiler* profiler, const Plan::Step& s, const std::string& plan, int64_t count, int64_t grain,
              F&& body) {
  if (!profiler || pool.threads() == 1 || count <= grain) return pool.parallel_for_aligned(count, grain, body);
  auto timed = [&](int64_t begin, int64_t end, int thread) {
    if (ThreadPool::worker_index() == 0) return body(begin, end, thread);
    const int64_t start = profiler->now();
    body(begin, end, thread);
    ProfileEvent e = op_event(s, plan, start, profiler->now());
    e.kind = ProfileKind::chunk;
    e.flops = 0;
    e.chunk = thread;
    profiler->record(e);
  };
  pool.parallel_for_aligned(count, grain, timed);
}

}  // namespace

const Plan::Slot& Plan::input(const std::string& name) const {
  auto it = inputs_.find(name);
  if (it == inputs_.end()) fail("plan ", name_, ": no input '", name, "'");
  return it->second;
}

const Plan::Slot& Plan::output(const std::string& name) const {
  auto it = outputs_.find(name);
  if (it == outputs_.end()) fail("plan ", name_, ": no output '", name, "'");
  return it->second;
}

std::unique_ptr<Plan> Plan::build(const Graph& g, WeightStorePacked& weights, const PlanOptions& options) {
  auto plan = std::unique_ptr<Plan>(new Plan());
  plan->name_ = g.name();
  plan->table_ = &kernels::kernel_table(options.isa);
  const auto& nodes = g.nodes();
  const int end = static_cast<int>(nodes.size());

  // Lifetimes: inputs from step 0, activations from their producer, to their last reader (outputs: the end).
  std::vector<int> first(g.values().size(), -1), last(g.values().size(), -1);
  for (ValueId id : g.inputs()) first[id] = last[id] = 0;
  for (int i = 0; i < end; ++i) {
    first[nodes[i].output] = last[nodes[i].output] = i;
    for (ValueId in : nodes[i].inputs)
      if (first[in] >= 0) last[in] = std::max(last[in], i);
  }
  std::vector<bool> is_output(g.values().size(), false);
  for (const auto& [name, id] : g.outputs()) {
    if (first[id] < 0) fail("plan ", g.name(), ": output '", name, "' is a weight or constant");
    last[id] = end, is_output[id] = true;
  }
  std::vector<bool> is_input(g.values().size(), false);
  for (ValueId id : g.inputs()) is_input[id] = true;

  // GEMMs stored straight into their column slices: the slices' outputs live from the GEMM on, the merged
  // product is never allocated and the Slice nodes run no step.
  std::vector<std::vector<int>> readers(g.values().size());
  for (int i = 0; i < end; ++i)
    for (ValueId in : nodes[i].inputs) readers[in].push_back(i);
  std::vector<std::vector<int>> direct(nodes.size());  // node -> its slice readers
  std::vector<bool> absorbed(nodes.size(), false), unallocated(g.values().size(), false);
  for (int i = 0; i < end; ++i) {
    direct[i] = slice_readers(g, readers, is_output, i);
    if (direct[i].empty()) continue;
    unallocated[nodes[i].output] = true;
    for (int r : direct[i]) absorbed[r] = true, first[nodes[r].output] = i;
  }
  // Attentions over two-part keys: the Concats' parts live until the Attention reads them.
  std::vector<std::vector<int>> joint(nodes.size());  // Attention node -> its key and value Concats
  for (int i = 0; i < end; ++i) {
    joint[i] = joint_parts(g, readers, is_output, i);
    for (int c : joint[i]) {
      absorbed[c] = true, unallocated[nodes[c].output] = true;
      for (ValueId part : nodes[c].inputs)
        if (first[part] >= 0) last[part] = std::max(last[part], i);
    }
  }

  std::map<std::string, int> external;
  for (const std::string& name : options.external_inputs) {
    const ValueId id = g.find(name);
    if (id < 0 || g.value(id).role != Role::Input) fail("plan ", g.name(), ": external input '", name, "' is not an input");
    external[name] = static_cast<int>(plan->external_names_.size());
    plan->external_names_.push_back(name);
  }

  GreedyPlanner planner;
  std::vector<size_t> buffer(g.values().size(), SIZE_MAX);
  for (ValueId id = 0; id < ValueId(g.values().size()); ++id) {
    if (first[id] < 0 || unallocated[id] || (is_input[id] && external.count(g.value(id).name))) continue;
    const Value& v = g.value(id);
    buffer[id] = planner.add_buffer(size_t(numel(v.shape)) * dtype_size(v.dtype), first[id], last[id]);
  }
  for (const Node& n : nodes) {
    // A conv adding its skip connection may write over it (its epilogue reads each value before the store).
    if (!elementwise_in_place(n.op) && n.op != Op::Conv2dResidual) continue;
    const ValueId in = n.op == Op::Conv2dResidual ? n.inputs[3] : n.inputs[0];
    if (buffer[in] == SIZE_MAX || is_input[in] || is_output[in] || last[in] != first[n.output]) continue;
    if (g.value(in).shape != g.value(n.output).shape || g.value(in).dtype != g.value(n.output).dtype) continue;
    planner.allow_in_place(buffer[n.output], buffer[in]);
  }
  planner.plan();
  std::string why;
  if (!planner.check_no_overlap(&why)) fail("plan ", g.name(), ": memory plan overlaps: ", why);  // a planner bug
  plan->stats_.arena_bytes = planner.arena_bytes();
  plan->stats_.lower_bound_bytes = planner.lower_bound_bytes();
  plan->stats_.naive_bytes = planner.naive_bytes();

  auto operand = [&](ValueId id, bool gemm_weight) {
    const Value& v = g.value(id);
    Operand o;
    o.shape = v.shape;
    o.dtype = v.dtype;
    if (v.role == Role::Weight) {
      o.in_arena = false;
      if (!gemm_weight) {
        const Tensor& t = weights.plain(v.name);
        o.data = t.data();
        plan->stats_.weight_bytes += t.nbytes();
      }
    } else if (v.role == Role::Constant) {
      o.in_arena = false;
      o.data = v.data.data();
      o.dtype = v.data.dtype();
      if (o.dtype != DType::F32 && o.dtype != DType::U8) fail("plan ", g.name(), ": constant '", v.name, "' is ", dtype_name(o.dtype));
    } else if (auto it = external.find(v.name); v.role == Role::Input && it != external.end()) {
      o.in_arena = false;
      o.external = it->second;
    } else {
      o.offset = planner.offset(buffer[id]);
    }
    return o;
  };

  for (int i = 0; i < end; ++i) {
    const Node& n = nodes[i];
    if (absorbed[i]) continue;
    Step s;
    s.op = n.op;
    s.name = n.name;
    s.flops = node_flops(g, n);
    s.attrs = n.attrs;
    const bool gemm = gemm_op(n.op);
    for (size_t j = 0; j < n.inputs.size(); ++j) {
      const bool part = !joint[i].empty() && (j == 1 || j == 2);
      const Node* concat = part ? &nodes[size_t(joint[i][j - 1])] : nullptr;
      s.in.push_back(operand(concat ? concat->inputs[0] : n.inputs[j], gemm && j == 1));
      if (concat) s.tail.push_back(operand(concat->inputs[1], false));
    }
    if (direct[i].empty()) {
      s.out = operand(n.output, false);
    } else {
      s.out.shape = g.value(n.output).shape;
      for (int r : direct[i])
        s.segments.push_back({int64_t(nodes[r].attrs.scalar("start")), int64_t(nodes[r].attrs.scalar("length")),
                              operand(nodes[r].output, false)});
    }
    if (gemm) {
      const Value& w = g.value(n.inputs[1]);
      if (w.role != Role::Weight) fail("plan ", g.name(), ": node '", n.name, "' multiplies by a computed tensor; only weights are supported");
      s.packed = &weights.packed(w.name);
      plan->stats_.weight_bytes += s.packed->nbytes();
      s.n = w.shape[0];
      s.k = numel(w.shape) / s.n;
      s.m = numel(g.value(n.inputs[0]).shape) / s.k;
      plan->scratch_floats_ =
          std::max(plan->scratch_floats_, kernels::gemm_scratch_bytes(s.m, s.k, s.n) / sizeof(float));
      if (n.op == Op::Conv2d || n.op == Op::Conv2dResidual) {
        s.m = numel(g.value(n.output).shape) / s.n;  // output pixels
        plan->scratch_floats_ = std::max(plan->scratch_floats_, (kernels::conv2d_scratch_bytes(w.shape[1], w.shape[2], w.shape[3], s.n) + 3) / sizeof(float));
      }
    }
    if (n.op == Op::Add || n.op == Op::Sub || n.op == Op::Mul) {
      s.stride_a = broadcast_strides(g.value(n.inputs[0]).shape, s.out.shape);
      s.stride_b = broadcast_strides(g.value(n.inputs[1]).shape, s.out.shape);
    }
    if (n.op == Op::Attention)
      plan->scratch_floats_ = std::max(plan->scratch_floats_, kernels::attention_scratch_floats(g.value(n.inputs[1]).shape[0]));
    plan->stats_.flops += s.flops;
    plan->steps_.push_back(std::move(s));
  }
  for (ValueId id : g.inputs())
    if (!external.count(g.value(id).name))
      plan->inputs_[g.value(id).name] = Slot{planner.offset(buffer[id]), g.value(id).shape, g.value(id).dtype};
  for (const auto& [name, id] : g.outputs())
    plan->outputs_[name] = Slot{planner.offset(buffer[id]), g.value(id).shape, g.value(id).dtype};
  plan->stats_.steps = plan->steps_.size();
  return plan;
}

void Plan::run(std::byte* arena, float* scratch, ThreadPool& pool, const void* const* externals, Profiler* profiler) const {
  const kernels::KernelTable& kt = *table_;
  if (!external_names_.empty() && !externals) fail("plan ", name_, ": run without its external inputs");
  // Operands are resolved on the calling thread before any work is split, so a thread-local suffices (and
  // keeps concurrent sessions running the same plan apart).
  current_externals = externals;
  // Profiled, one clock read per step: a step begins where the previous one ended (a clock read costs about
  // as much as recording the event).
  int64_t op_begin = profiler ? profiler->now() : 0;
  for (const Step& s : steps_) {
    float* y = at(arena, s.out);
    const int64_t count = numel(s.out.shape);
    switch (s.op) {
      case Op::Linear:
      case Op::LinearGeluTanh:
      case Op::LinearGatedResidual: {
        kernels::GemmArgs a;
        a.m = s.m, a.n = s.n, a.k = s.k;
        a.a = read(arena, s.in[0]);
        a.lda = s.k;
        a.w = s.packed->data();
        a.bias = s.in.size() >= 3 ? read(arena, s.in[2]) : nullptr;
        a.c = y;
        a.ldc = s.n;
        a.epilogue = s.op == Op::LinearGeluTanh ? kernels::Epilogue::gelu_tanh
                   : s.op == Op::LinearGatedResidual ? kernels::Epilogue::gated_residual
                   : a.bias ? kernels::Epilogue::bias : kernels::Epilogue::none;
        if (s.op == Op::LinearGatedResidual) a.residual = read(arena, s.in[3]), a.gate = read(arena, s.in[4]);
        const bool bf16 = s.packed->dtype() == DType::BF16;
        auto gemm = bf16 ? kt.bf16_gemm : kt.f32_gemm;
        parallel(pool, profiler, s, name_, s.n, kernels::kPanel, [&](int64_t begin, int64_t end, int thread) {
          kernels::GemmArgs part = a;
          part.scratch = scratch + size_t(thread) * scratch_floats_;
          part.scratch_bytes = scratch_floats_ * sizeof(float);
          if (s.segments.empty()) {
            part.n_begin = begin, part.n_end = end;
            return gemm(part);
          }
          // Each slice is the GEMM of its columns: its weight panels, its bias, its own rows of `length`.
          for (const Step::Segment& seg : s.segments) {
            const int64_t lo = std::max(begin, seg.start), hi = std::min(end, seg.start + seg.length);
            if (lo >= hi) continue;
            kernels::GemmArgs cols = part;
            cols.n = seg.length;
            cols.w = bf16 ? static_cast<const void*>(s.packed->data_as<uint16_t>() + kernels::packed_bf16_elements(seg.start, s.k))
                          : static_cast<const void*>(s.packed->data_as<float>() + kernels::packed_f32_elements(seg.start, s.k));
            if (cols.bias) cols.bias += seg.start;
            cols.c = at(arena, seg.out);
            cols.ldc = seg.length;
            cols.n_begin = lo - seg.start, cols.n_end = hi - seg.start;
            gemm(cols);
          }
        });
        break;
      }
      case Op::Conv2d:
      case Op::Conv2dResidual: {
        kernels::Conv2dArgs c;
        const Shape& x = s.in[0].shape;
        c.h = x[0], c.w = x[1], c.ci = x[2];
        c.ho = s.out.shape[0], c.wo = s.out.shape[1], c.co = s.n;
        c.kh = s.in[1].shape[1], c.kw = s.in[1].shape[2];
        c.stride = int64_t(s.attrs.scalar("stride"));
        c.pad_top = s.attrs.list("pad")[0], c.pad_left = s.attrs.list("pad")[1];
        c.x = read(arena, s.in[0]);
        c.weight = s.packed->data();
        c.bias = s.in.size() >= 3 ? read(arena, s.in[2]) : nullptr;
        c.residual = s.op == Op::Conv2dResidual ? read(arena, s.in[3]) : nullptr;
        c.y = y;
        auto gemm = s.packed->dtype() == DType::BF16 ? kt.bf16_gemm : kt.f32_gemm;
        // Split by strips of output pixels: each thread gathers and multiplies its own.
        parallel(pool, profiler, s, name_, s.m, kernels::kConvStrip, [&](int64_t begin, int64_t end, int thread) {
          kernels::Conv2dArgs part = c;
          part.m_begin = begin, part.m_end = end;
          part.scratch = scratch + size_t(thread) * scratch_floats_;
          part.scratch_bytes = scratch_floats_ * sizeof(float);
          kernels::conv2d(part, gemm);
        });
        break;
      }
      case Op::AvgPool2d: {
        const int64_t k = int64_t(s.attrs.scalar("kernel"));
        const int64_t W = s.in[0].shape[1], C = s.in[0].shape[2], Ho = s.out.shape[0], Wo = s.out.shape[1];
        const float* x = read(arena, s.in[0]);
        const float inv = 1.0f / float(k * k);
        for (int64_t oy = 0; oy < Ho; ++oy)
          for (int64_t ox = 0; ox < Wo; ++ox) {
            float* out = y + (oy * Wo + ox) * C;
            std::fill(out, out + C, 0.0f);
            for (int64_t dy = 0; dy < k; ++dy)
              for (int64_t dx = 0; dx < k; ++dx) {
                const float* in = x + ((oy * k + dy) * W + ox * k + dx) * C;
                for (int64_t c = 0; c < C; ++c) out[c] += in[c];
              }
            for (int64_t c = 0; c < C; ++c) out[c] *= inv;
          }
        break;
      }
      case Op::Transpose: {
        const auto& perm = s.attrs.list("perm");
        const Shape& in = s.in[0].shape;
        const size_t rank = in.size();
        if (rank > 8) fail("plan ", name_, ": Transpose beyond rank 8");
        std::array<int64_t, 8> in_strides{}, index{};
        in_strides[rank - 1] = 1;
        for (size_t d = rank - 1; d-- > 0;) in_strides[d] = in_strides[d + 1] * in[d + 1];
        const float* x = read(arena, s.in[0]);
        for (int64_t flat = 0; flat < count; ++flat) {
          int64_t source = 0;
          for (size_t d = 0; d < rank; ++d) source += index[d] * in_strides[size_t(perm[d])];
          y[flat] = x[source];
          for (size_t d = rank; d-- > 0;) {
            if (++index[d] < s.out.shape[d]) break;
            index[d] = 0;
          }
        }
        break;
      }
      case Op::Attention: {
        kernels::AttentionArgs a;
        a.tq = s.in[0].shape[0], a.tk = s.in[1].shape[0] + (s.tail.empty() ? 0 : s.tail[0].shape[0]);
        a.heads = int64_t(s.attrs.scalar("heads")), a.head_dim = int64_t(s.attrs.scalar("head_dim"));
        a.q = read(arena, s.in[0]), a.k = read(arena, s.in[1]), a.v = read(arena, s.in[2]);
        if (!s.tail.empty()) a.k_tail = read(arena, s.tail[0]), a.v_tail = read(arena, s.tail[1]), a.tk_head = s.in[1].shape[0];
        a.ldq = a.ldk = a.ldv = a.ldo = a.heads * a.head_dim;
        if (s.in.size() == 4) {
          a.mask = read<uint8_t>(arena, s.in[3]);
          a.mask_per_query = s.in[3].shape.size() == 2;
        }
        a.scale = float(1.0 / std::sqrt(double(a.head_dim)));
        a.out = y;
        if (a.heads >= pool.threads()) {
          parallel(pool, profiler, s, name_, a.heads, 1, [&](int64_t begin, int64_t end, int thread) {
            kernels::AttentionArgs part = a;
            part.head_begin = begin, part.head_end = end;
            part.scratch = scratch + size_t(thread) * scratch_floats_;
            kt.attention(part);
          });
          break;
        }
        // Fewer heads than threads (the VAE encoder's one head over all its pixels): split the queries, which
        // are independent, in chunks of 16 rows.
        parallel(pool, profiler, s, name_, a.tq, 16, [&](int64_t begin, int64_t end, int thread) {
          kernels::AttentionArgs part = a;
          part.tq = end - begin;
          part.q += begin * a.ldq;
          part.out += begin * a.ldo;
          if (part.mask && part.mask_per_query) part.mask += begin * a.tk;
          part.head_begin = 0, part.head_end = a.heads;
          part.scratch = scratch + size_t(thread) * scratch_floats_;
          kt.attention(part);
        });
        break;
      }
      case Op::LayerNorm:
      case Op::RMSNorm:
      case Op::RMSNormSiLU:
      case Op::LayerNormScaleShift:
      case Op::RMSNormRope: {
        kernels::RowArgs a;
        a.c = s.out.shape.back();
        a.rows = count / a.c;
        a.x = read(arena, s.in[0]);
        a.y = y;
        a.eps = float(s.attrs.scalar("eps"));
        if (s.in.size() >= 2) a.weight = read(arena, s.in[1]);
        if (s.op != Op::RMSNormRope && s.in.size() >= 3) a.bias = read(arena, s.in[2]);
        auto norm = s.op == Op::RMSNorm || s.op == Op::RMSNormRope || s.op == Op::RMSNormSiLU ? kt.rms_norm : kt.layer_norm;
        parallel(pool, profiler, s, name_, a.rows, 1, [&](int64_t begin, int64_t end, int) {
          kernels::RowArgs part = a;
          part.row_begin = begin, part.row_end = end;
          norm(part);
          // SiLU on the rows just normalized, while they are in cache.
          if (s.op == Op::RMSNormSiLU) kt.silu(y + begin * a.c, y + begin * a.c, (end - begin) * a.c);
        });
        if (s.op != Op::RMSNormRope) break;
        [[fallthrough]];
      }
      case Op::Rope: {
        const size_t table = s.op == Op::Rope ? 1 : 2;
        kernels::RopeArgs a;
        a.tokens = s.out.shape[0];
        a.heads = int64_t(s.attrs.scalar("heads"));
        a.half = s.out.shape[1] / a.heads / 2;
        a.x = s.op == Op::Rope ? read(arena, s.in[0]) : y;
        a.y = y;
        a.cos = read(arena, s.in[table]);
        a.sin = read(arena, s.in[table + 1]);
        parallel(pool, profiler, s, name_, a.tokens, 1, [&](int64_t begin, int64_t end, int) {
          kernels::RopeArgs part = a;
          part.row_begin = begin, part.row_end = end;
          kt.rope(part);
        });
        break;
      }
      case Op::GeluTanh: kt.gelu_tanh(read(arena, s.in[0]), y, count); break;
      case Op::SiLU: kt.silu(read(arena, s.in[0]), y, count); break;
      case Op::GeluErf: {
        const float* x = read(arena, s.in[0]);
        for (int64_t i = 0; i < count; ++i) y[i] = float(0.5 * x[i] * (1.0 + std::erf(x[i] / std::sqrt(2.0))));
        break;
      }
      case Op::Sigmoid: {
        const float* x = read(arena, s.in[0]);
        for (int64_t i = 0; i < count; ++i) y[i] = float(1.0 / (1.0 + std::exp(-double(x[i]))));
        break;
      }
      case Op::Affine: {
        const float* x = read(arena, s.in[0]);
        const float alpha = float(s.attrs.scalar("alpha")), beta = float(s.attrs.scalar("beta"));
        for (int64_t i = 0; i < count; ++i) y[i] = alpha * x[i] + beta;
        break;
      }
      case Op::Add:
      case Op::Sub:
      case Op::Mul: {
        const float* a = read(arena, s.in[0]);
        const float* b = read(arena, s.in[1]);
        if (s.op == Op::Add && s.in[0].shape == s.out.shape && s.in[1].shape == s.out.shape) {
          // Same shapes (the residual adds): the vector kernel, split across the pool (elementwise, so any
          // split gives the same bytes).
          parallel(pool, profiler, s, name_, count, kElementwiseGrain, [&](int64_t begin, int64_t end, int) {
            kt.add(a + begin, b + begin, y + begin, end - begin);
          });
          break;
        }
        const Shape& shape = s.out.shape;
        const int64_t inner = shape.empty() ? 1 : shape.back();
        const int64_t rank = int64_t(shape.size());
        std::array<int64_t, 8> index{};
        if (rank > 8) fail("plan ", name_, ": broadcasting beyond rank 8");
        for (int64_t flat = 0; flat < count; flat += inner) {
          int64_t ia = 0, ib = 0;
          for (int64_t d = 0; d + 1 < rank; ++d) ia += index[d] * s.stride_a[d], ib += index[d] * s.stride_b[d];
          const int64_t sa = rank ? s.stride_a[rank - 1] : 0, sb = rank ? s.stride_b[rank - 1] : 0;
          for (int64_t j = 0; j < inner; ++j) {
            const float u = a[ia + j * sa], v = b[ib + j * sb];
            y[flat + j] = s.op == Op::Add ? u + v : s.op == Op::Sub ? u - v : u * v;
          }
          for (int64_t d = rank - 2; d >= 0; --d) {
            if (++index[d] < shape[d]) break;
            index[d] = 0;
          }
        }
        break;
      }
      case Op::Concat: {
        int64_t outer, dim, inner;
        const int64_t axis = int64_t(s.attrs.scalar("axis"));
        split(s.out.shape, axis, outer, dim, inner);
        const size_t elem = dtype_size(s.out.dtype);
        int64_t offset = 0;
        for (const Operand& in : s.in) {
          int64_t xo, xd, xi;
          split(in.shape, axis, xo, xd, xi);
          const std::byte* x = read<std::byte>(arena, in);
          for (int64_t o = 0; o < outer; ++o)
            std::memcpy(reinterpret_cast<std::byte*>(y) + size_t((o * dim + offset) * inner) * elem, x + size_t(o * xd * inner) * elem,
                        size_t(xd * inner) * elem);
          offset += xd;
        }
        break;
      }
      case Op::Slice: {
        int64_t outer, dim, inner;
        split(s.in[0].shape, int64_t(s.attrs.scalar("axis")), outer, dim, inner);
        const int64_t start = int64_t(s.attrs.scalar("start")), length = int64_t(s.attrs.scalar("length"));
        const float* x = read(arena, s.in[0]);
        for (int64_t o = 0; o < outer; ++o)
          std::memcpy(y + o * length * inner, x + (o * dim + start) * inner, size_t(length * inner) * sizeof(float));
        break;
      }
      case Op::Reshape:
        std::memmove(y, read(arena, s.in[0]), size_t(count) * sizeof(float));
        break;
      case Op::Sinusoid: {
        const int64_t half = int64_t(s.attrs.scalar("dim")) / 2;
        const double t = double(read(arena, s.in[0])[0]) * s.attrs.scalar("scale");
        for (int64_t i = 0; i < half; ++i) {
          const double arg = t * std::pow(10000.0, -double(i) / double(half));
          y[i] = float(std::cos(arg)), y[half + i] = float(std::sin(arg));
        }
        break;
      }
      case Op::Patchify: {
        const auto& p = s.attrs.list("patch");
        const Shape& in = s.in[0].shape;
        const int64_t C = in[0], F = in[1], H = in[2], W = in[3];
        const int64_t gh = H / p[1], gw = W / p[2], features = C * p[0] * p[1] * p[2];
        const float* x = read(arena, s.in[0]);
        for (int64_t f = 0; f < F / p[0]; ++f)
          for (int64_t h = 0; h < gh; ++h)
            for (int64_t w = 0; w < gw; ++w) {
              float* row = y + ((f * gh + h) * gw + w) * features;
              for (int64_t c = 0; c < C; ++c)
                for (int64_t kf = 0; kf < p[0]; ++kf)
                  for (int64_t kh = 0; kh < p[1]; ++kh)
                    for (int64_t kw = 0; kw < p[2]; ++kw)
                      *row++ = x[((c * F + f * p[0] + kf) * H + h * p[1] + kh) * W + w * p[2] + kw];
            }
        break;
      }
      case Op::ReduceMean:
      case Op::ReduceRms: {
        int64_t outer, dim, inner;
        split(s.in[0].shape, int64_t(s.attrs.scalar("axis")), outer, dim, inner);
        const float* x = read(arena, s.in[0]);
        for (int64_t o = 0; o < outer; ++o)
          for (int64_t e = 0; e < inner; ++e) {
            double acc = 0;
            for (int64_t d = 0; d < dim; ++d) {
              const double v = x[(o * dim + d) * inner + e];
              acc += s.op == Op::ReduceMean ? v : v * v;
            }
            acc /= double(dim);
            y[o * inner + e] = float(s.op == Op::ReduceMean ? acc : std::sqrt(acc));
          }
        break;
      }
      case Op::MaskedMean: {
        const float* x = read(arena, s.in[0]);
        const uint8_t* mask = read<uint8_t>(arena, s.in[1]);
        const int64_t T = s.in[0].shape[0], C = s.in[0].shape[1];
        int64_t valid = 0;
        for (int64_t t = 0; t < T; ++t) valid += mask[t] != 0;
        for (int64_t c = 0; c < C; ++c) {
          double acc = 0;
          for (int64_t t = 0; t < T; ++t)
            if (mask[t]) acc += x[t * C + c];
          y[c] = valid ? float(acc / double(valid)) : 0.0f;
        }
        break;
      }
    }
    if (profiler) {
      const int64_t op_end = profiler->now();
      profiler->record(op_event(s, name_, op_begin, op_end));
      op_begin = op_end;
    }
  }
}

}  // namespace wam
