// Differential test of the engine: every compiled plan (prologue, the step at each interval, scheduler) run
// by the executor on every ISA this host has, against the reference executor on the same graph; tiny and small
// in both task layouts (RoboTwin, and LIBERO's odd A = 7, P = 8 and 98 video tokens).
#include "engine/plan.h"

#include <sys/mman.h>
#include <unistd.h>

#include <cstddef>
#include <cstdint>
#include <ostream>
#include <vector>

#include "engine/arena.h"
#include "engine/reference_executor.h"
#include "graph/builders/blocks.h"
#include "graph/pipeline.h"
#include "tests/graph/passes/pass_test_util.h"
#include "tests/kernels/kernel_test_util.h"

namespace wam {
namespace {

using testing::all_close;

struct Case {
  std::string preset;
  kernels::Isa isa;
  DType dtype;
  std::string task = "robotwin";  // libero: A = 7, P = 8, 98 video tokens (docs/synth.md)
};

void PrintTo(const Case& c, std::ostream* os) {
  *os << c.preset << " " << c.task << " " << kernels::isa_name(c.isa) << " " << dtype_name(c.dtype);
}

class PlanTest : public ::testing::TestWithParam<Case> {};

TEST_P(PlanTest, EveryPlanMatchesTheReferenceExecutor) {
  const Case c = GetParam();
  WAM_SKIP_UNSUPPORTED_ISA(c.isa);
  testing::PassFixture f(c.preset, c.task);
  const ModelConfig& config = f.model->config;
  const CompiledModel m = compile_model(config, f.model->student_graphs(), f.model->all_weights(), {false, {1, 2, 4}}, f.ctx.evaluate);
  const TensorMap resolved = m.resolve_weights();
  WeightStorePacked weights(resolved, c.dtype);
  ThreadPool pool(2);
  PlanOptions options{c.dtype, c.isa, pool.threads(), {}};
  Arena arena;
  const double atol = c.dtype == DType::BF16 ? testing::kBf16Atol : testing::kAtol;
  const double rtol = c.dtype == DType::BF16 ? testing::kBf16Rtol : testing::kRtol;

  const TensorMap pro_in = {{"text", f.inputs.text}, {"context_mask", f.prologue.at("context_mask")}, {"obs_latent", f.inputs.obs_latent},
                            {"state", Tensor::from_f32({config.proprio_dim}, normalize_state(f.inputs.state.to_f32(), f.model->stats.state_mean, f.model->stats.state_std))}};
  // The instruction's plan first; the prologue reads its outputs in place (the reference's, so that each plan
  // is compared on the same inputs).
  ASSERT_FALSE(m.instruction.nodes().empty());
  auto instruction = Plan::build(m.instruction, weights, options);
  const TensorMap instruction_out = run_plan(*instruction, pro_in, arena, pool);
  const TensorMap instruction_ref = run_reference(m.instruction, resolved, pro_in);
  for (const auto& [name, t] : instruction_ref) EXPECT_TRUE(all_close(instruction_out.at(name), t, atol, rtol)) << name;
  TensorMap pro_in_split = pro_in;
  PlanOptions pro_options = options;
  for (const auto& [name, t] : instruction_ref) pro_in_split[name] = t, pro_options.external_inputs.push_back(name);
  auto prologue = Plan::build(m.prologue, weights, pro_options);
  const TensorMap context = run_plan(*prologue, pro_in_split, arena, pool);
  const TensorMap context_ref = run_reference(m.prologue, resolved, pro_in_split);
  for (const auto& [name, t] : context_ref) EXPECT_TRUE(all_close(context.at(name), t, atol, rtol)) << name;
  // The planner's target on the real plans: arena <= 1.05 x the largest simultaneously-live total. The tiny
  // preset's buffers are a few hundred bytes, where 64-byte alignment alone costs more than 5%: bounds only.
  const double target = c.preset == "tiny" ? 2.0 : 1.05;
  auto planned_well = [&](const Plan& p) {
    return p.stats().arena_bytes >= p.stats().lower_bound_bytes && p.stats().arena_bytes <= p.stats().naive_bytes &&
           double(p.stats().arena_bytes) <= target * double(p.stats().lower_bound_bytes);
  };
  EXPECT_TRUE(planned_well(*prologue));
  EXPECT_TRUE(planned_well(*instruction));

  TensorMap step_in = context_ref;
  step_in["x"] = f.inputs.noise;
  step_in["context_mask"] = f.prologue.at("context_mask");
  // The step reads the prologue's outputs in place (external inputs), as a session runs it.
  for (const auto& [name, t] : context_ref) options.external_inputs.push_back(name);
  for (size_t i = 0; i < m.steps.size(); ++i) {
    auto step = Plan::build(m.steps[i], weights, options);
    EXPECT_EQ(step->external_inputs().size(), context_ref.size());
    EXPECT_TRUE(planned_well(*step)) << m.intervals[i].label;
    const TensorMap got = run_plan(*step, step_in, arena, pool);
    const TensorMap want = run_reference(m.steps[i], resolved, step_in);
    for (const char* out : {"velocity", "hidden"})
      EXPECT_TRUE(all_close(got.at(out), want.at(out), atol, rtol)) << m.intervals[i].label << " " << out;
  }

  const ActionConfig& ac = config.action;
  const TensorMap sched_in = {{"action_hidden", Tensor::from_f32({ac.horizon, ac.hidden_dim}, testing::random_floats(size_t(ac.horizon * ac.hidden_dim), 1))},
                              {"action_velocity", Tensor::from_f32({ac.horizon, ac.action_dim}, testing::random_floats(size_t(ac.horizon * ac.action_dim), 2))},
                              {"state", Tensor::from_f32({config.proprio_dim}, testing::random_floats(size_t(config.proprio_dim), 3))},
                              {"text", f.inputs.text}, {"text_mask", f.inputs.text_mask}};
  options.external_inputs.clear();
  auto scheduler = Plan::build(m.scheduler, weights, options);
  EXPECT_TRUE(planned_well(*scheduler));
  const TensorMap got = run_plan(*scheduler, sched_in, arena, pool);
  const TensorMap want = run_reference(m.scheduler, resolved, sched_in);
  for (const char* out : {"risk", "benefit"}) EXPECT_TRUE(all_close(got.at(out), want.at(out), atol, rtol)) << out;
}

// fp32 results do not depend on the thread count (fixed reduction order).
TEST(PlanDeterminism, Fp32ResultsAreIdenticalForAnyThreadCount) {
  testing::PassFixture f("small");
  const CompiledModel m = compile_model(f.model->config, f.model->student_graphs(), f.model->all_weights(), {false, {1}}, f.ctx.evaluate);
  const TensorMap resolved = m.resolve_weights();
  WeightStorePacked weights(resolved, DType::F32);
  TensorMap in = f.prologue;
  TensorMap pro_in = {{"text", f.inputs.text}, {"context_mask", f.prologue.at("context_mask")}, {"obs_latent", f.inputs.obs_latent},
                      {"state", Tensor::zeros(DType::F32, {f.model->config.proprio_dim})}};
  std::vector<float> first;
  for (int threads : {1, 2, 3}) {
    ThreadPool pool(threads);
    Arena arena;
    const PlanOptions options{DType::F32, kernels::best_isa(), threads, {}};
    PlanOptions pro_options = options;  // the prologue reads the instruction plan's outputs in place
    for (const auto& [name, t] : run_plan(*Plan::build(m.instruction, weights, options), pro_in, arena, pool))
      pro_in[name] = t, pro_options.external_inputs.push_back(name);
    TensorMap step_in = run_plan(*Plan::build(m.prologue, weights, pro_options), pro_in, arena, pool);
    step_in["x"] = f.inputs.noise;
    step_in["context_mask"] = f.prologue.at("context_mask");
    const std::vector<float> u = run_plan(*Plan::build(m.steps[0], weights, options), step_in, arena, pool).at("velocity").to_f32();
    if (first.empty()) first = u;
    else EXPECT_EQ(u, first) << threads << " threads";
  }
}

// A Linear that only column slices at panel boundaries read (the compiler's merged q/k/v and cross-attention
// K/V) stores each slice's columns straight into that slice's buffer: one step, no buffer for the merged
// product, the reference executor's outputs. A slice off a panel boundary, or another reader, keeps the copies.
TEST(PlanSlices, AMergedLinearStoresIntoItsSlices) {
  enum Variant { aligned, unaligned, other_reader };
  for (kernels::Isa isa : testing::all_isas()) {
    if (!kernels::isa_supported(isa)) continue;
    for (DType dtype : {DType::F32, DType::BF16})
      for (Variant variant : {aligned, unaligned, other_reader}) {
        Graph g("slices");
        const ValueId x = g.add_input("x", DType::F32, {5, 40});
        const ValueId y = g.add_node(Op::Linear, "merged", {x, g.add_weight("w", {80, 40}), g.add_weight("b", {80})});
        const std::vector<std::pair<int64_t, int64_t>> parts =
            variant == unaligned ? std::vector<std::pair<int64_t, int64_t>>{{0, 30}, {30, 18}, {48, 32}}
                                 : std::vector<std::pair<int64_t, int64_t>>{{0, 32}, {32, 16}, {48, 32}};
        for (size_t i = 0; i < parts.size(); ++i) {
          const std::string name = "part" + std::to_string(i);
          g.add_output(name, g.add_node(Op::Slice, name, {y}, Attrs().set("axis", 1).set("start", double(parts[i].first)).set("length", double(parts[i].second))));
        }
        if (variant == other_reader) g.add_output("twice", g.add_node(Op::Add, "twice", {y, y}));
        const TensorMap w = {{"w", Tensor::from_f32({80, 40}, testing::random_floats(80 * 40, 1))},
                             {"b", Tensor::from_f32({80}, testing::random_floats(80, 2))}};
        const TensorMap in = {{"x", Tensor::from_f32({5, 40}, testing::random_floats(5 * 40, 3))}};
        WeightStorePacked weights(w, dtype);
        ThreadPool pool(2);
        auto plan = Plan::build(g, weights, PlanOptions{dtype, isa, pool.threads(), {}});
        const std::string what = cat(kernels::isa_name(isa), " ", dtype_name(dtype), " variant ", int(variant));
        EXPECT_EQ(plan->stats().steps, variant == aligned ? 1u : variant == unaligned ? 4u : 5u) << what;
        // Aligned: the input and the three slices, all live at the GEMM; no 5 x 80 product.
        if (variant == aligned) {
          EXPECT_EQ(plan->arena_bytes(), size_t(832 + 640 + 320 + 640)) << what;
        }
        Arena arena;
        const TensorMap got = run_plan(*plan, in, arena, pool), want = run_reference(g, w, in);
        const double atol = dtype == DType::BF16 ? testing::kBf16Atol : testing::kAtol;
        const double rtol = dtype == DType::BF16 ? testing::kBf16Rtol : testing::kRtol;
        for (const auto& [name, t] : want) EXPECT_TRUE(all_close(got.at(name), t, atol, rtol)) << what << " " << name;
      }
  }
}

// An Attention whose keys and values are Concats of two parts along the token axis (the action step's joint
// attention over the cached video keys and its own) reads the parts in place: the Concats run no step and
// have no buffer, and the outputs are the reference executor's. A Concat that something else reads, or k and
// v parts that meet at different rows, keep the copies.
TEST(PlanJointKeys, AnAttentionReadsTheConcatsParts) {
  enum Variant { joint, other_reader, uneven };
  for (kernels::Isa isa : testing::all_isas()) {
    if (!kernels::isa_supported(isa)) continue;
    for (Variant variant : {joint, other_reader, uneven}) {
      Graph g("joint");
      const int64_t width = 2 * 16;
      const ValueId q = g.add_input("q", DType::F32, {4, width});
      const ValueId k0 = g.add_input("k0", DType::F32, {6, width}), k1 = g.add_input("k1", DType::F32, {3, width});
      const int64_t v_head = variant == uneven ? 5 : 6;  // uneven: v's parts meet at row 5, k's at row 6
      const ValueId v0 = g.add_input("v0", DType::F32, {v_head, width}), v1 = g.add_input("v1", DType::F32, {9 - v_head, width});
      // The second parts are computed in the plan (as the action K/V are), so their buffers must outlive the Concat.
      const ValueId k1s = g.add_node(Op::Affine, "k1s", {k1}, Attrs().set("alpha", 2.0).set("beta", 0.5));
      const ValueId v1s = g.add_node(Op::Affine, "v1s", {v1}, Attrs().set("alpha", -1.0).set("beta", 0.25));
      const ValueId k = g.add_node(Op::Concat, "k", {k0, k1s}, Attrs().set("axis", 0.0));
      const ValueId v = g.add_node(Op::Concat, "v", {v0, v1s}, Attrs().set("axis", 0.0));
      // Something computed between the Concats and the Attention, which must not take the parts' memory.
      const ValueId q2 = g.add_node(Op::Affine, "q2", {q}, Attrs().set("alpha", 1.5).set("beta", 0.0));
      g.add_output("out", g.add_node(Op::Attention, "attention", {q2, k, v}, Attrs().set("heads", 2.0).set("head_dim", 16.0)));
      if (variant == other_reader) g.add_output("k_copy", k);
      TensorMap in;
      uint32_t seed = 20;
      for (const auto& [name, rows] : std::vector<std::pair<std::string, int64_t>>{{"q", 4}, {"k0", 6}, {"k1", 3}, {"v0", v_head}, {"v1", 9 - v_head}})
        in[name] = Tensor::from_f32({rows, width}, testing::random_floats(size_t(rows * width), seed++));
      WeightStorePacked weights(TensorMap{}, DType::F32);
      ThreadPool pool(2);
      auto plan = Plan::build(g, weights, PlanOptions{DType::F32, isa, pool.threads(), {"k0", "v0"}});
      const std::string what = cat(kernels::isa_name(isa), " variant ", int(variant));
      EXPECT_EQ(plan->stats().steps, variant == joint ? 4u : 6u) << what;
      Arena arena;
      const TensorMap got = run_plan(*plan, in, arena, pool), want = run_reference(g, TensorMap{}, in);
      for (const auto& [name, t] : want) EXPECT_TRUE(all_close(got.at(name), t, testing::kAtol, testing::kRtol)) << what << " " << name;
    }
  }
}

// Streams of different widths in one attention (graph/builders/blocks.h joint_attention; Motus's three experts): each
// stream projected from its own width into the shared head space, the first one's q and k rotated by RoPE (RoPE on
// a slice of the joined tokens: Motus's video stream), keys and values concatenated, one Attention with a U8 key mask
// itself a Concat of masks, the output split back per stream and projected to the stream's width. Every ISA's plan
// equals the reference executor, and each stream's slice equals an attention of its queries alone over all the keys.
struct JointStreams {
  Graph graph{"joint_streams"};
  TensorMap weights, inputs;
};

// Streams of widths 8, 6, 12 with 5, 3 and `rows2` tokens (the last `pad` of them masked out), 2 heads of 8.
JointStreams joint_streams(int64_t rows2, int64_t pad, bool check_rows) {
  JointStreams j;
  Graph& g = j.graph;
  const LoraMap no_lora;
  Builder b(g, no_lora);
  const std::vector<std::pair<int64_t, int64_t>> streams = {{5, 8}, {3, 6}, {rows2, 12}};  // tokens, width
  const Attrs attn = Attrs().set("heads", 2.0).set("head_dim", 8.0);
  const RopeTables rope = rope_1d(g, "rope", 5, 8);
  uint32_t seed = 40;
  std::vector<AttentionStream> parts;
  for (size_t i = 0; i < streams.size(); ++i) {
    const auto [rows, width] = streams[i];
    const std::string s = cat("s", i);
    const ValueId x = g.add_input(s, DType::F32, {rows, width});
    std::vector<float> values = testing::random_floats(size_t(rows * width), seed++);
    if (i == 2)  // the pad rows hold values far from the real ones: the mask alone keeps them out
      for (int64_t r = rows - pad; r < rows; ++r)
        for (int64_t c = 0; c < width; ++c) values[size_t(r * width + c)] = 40.0f * float((r + c) % 3) - 20.0f;
    j.inputs[s] = Tensor::from_f32({rows, width}, values);
    AttentionStream p;
    for (const char* w : {"q", "k", "v"}) {
      const std::string path = s + "." + w;
      j.weights[path + ".weight"] = Tensor::from_f32({16, width}, testing::random_floats(size_t(16 * width), 100 + seed++));
      j.weights[path + ".bias"] = Tensor::from_f32({16}, testing::random_floats(16, 100 + seed++));
      (w[0] == 'q' ? p.q : w[0] == 'k' ? p.k : p.v) = b.linear(path, x, 16);
    }
    if (i == 0) {
      p.q = b.op(Op::Rope, "s0.rope_q", {p.q, rope.cos, rope.sin}, Attrs().set("heads", 2.0));
      p.k = b.op(Op::Rope, "s0.rope_k", {p.k, rope.cos, rope.sin}, Attrs().set("heads", 2.0));
    }
    parts.push_back(p);
  }
  Tensor ones = Tensor::zeros(DType::U8, {8});
  std::fill_n(ones.mutable_data_as<uint8_t>(), 8, uint8_t(1));
  j.inputs["m"] = Tensor::zeros(DType::U8, {rows2});
  std::fill_n(j.inputs["m"].mutable_data_as<uint8_t>(), rows2 - pad, uint8_t(1));
  const ValueId mask = b.op(Op::Concat, "mask", {g.add_constant("ones", ones), g.add_input("m", DType::U8, {rows2})}, Attrs().set("axis", 0));
  const std::vector<ValueId> o = joint_attention(b, "joint", parts, mask, attn);
  for (size_t i = 0; i < o.size(); ++i) {
    const std::string s = cat("s", i);
    j.weights[s + ".o.weight"] = Tensor::from_f32({streams[i].second, 16}, testing::random_floats(size_t(16 * streams[i].second), 200 + seed++));
    g.add_output(cat("y", i), b.linear(s + ".o", o[i], streams[i].second, false));
    if (!check_rows) continue;
    // The same queries alone over the joined keys and values (the joint Concats, read twice).
    g.add_output(cat("o", i), o[i]);
    g.add_output(cat("alone", i),
                 b.op(Op::Attention, cat("alone", i), {parts[i].q, g.find("joint:joint_k"), g.find("joint:joint_v"), mask}, attn));
  }
  return j;
}

TEST(PlanJointStreams, StreamsOfDifferentWidthsShareOneAttention) {
  const JointStreams j = joint_streams(4, 1, true);
  const TensorMap want = run_reference(j.graph, j.weights, j.inputs);
  for (int i = 0; i < 3; ++i) EXPECT_EQ(want.at(cat("o", i)).to_f32(), want.at(cat("alone", i)).to_f32()) << i;
  for (kernels::Isa isa : testing::all_isas()) {
    if (!kernels::isa_supported(isa)) continue;
    for (DType dtype : {DType::F32, DType::BF16}) {
      WeightStorePacked weights(j.weights, dtype);
      ThreadPool pool(2);
      auto plan = Plan::build(j.graph, weights, PlanOptions{dtype, isa, pool.threads(), {}});
      Arena arena;
      const TensorMap got = run_plan(*plan, j.inputs, arena, pool);
      const bool bf16 = dtype == DType::BF16;
      for (const auto& [name, t] : want)
        EXPECT_TRUE(all_close(got.at(name), t, bf16 ? testing::kBf16Atol : testing::kAtol, bf16 ? testing::kBf16Rtol : testing::kRtol))
            << kernels::isa_name(isa) << " " << dtype_name(dtype) << " " << name;
    }
  }
}

// A stream of variable length (Motus's und stream) padded to the plan's length with its padded keys masked is exact:
// the other streams and the stream's real rows are those of the graph at the real length. Bitwise on the reference
// executor (the masked keys add exact zeros after every real one); within the fp32 tolerance on every ISA.
TEST(PlanJointStreams, APaddedStreamWithMaskedKeysIsExact) {
  const JointStreams padded = joint_streams(6, 2, false), real = joint_streams(4, 0, false);
  auto rows = [](const Tensor& t, int64_t n) {
    std::vector<float> v = t.to_f32();
    v.resize(size_t(n * t.dim(1)));
    return v;
  };
  const TensorMap a = run_reference(padded.graph, padded.weights, padded.inputs), b = run_reference(real.graph, real.weights, real.inputs);
  EXPECT_EQ(a.at("y0").to_f32(), b.at("y0").to_f32());
  EXPECT_EQ(a.at("y1").to_f32(), b.at("y1").to_f32());
  EXPECT_EQ(rows(a.at("y2"), 4), b.at("y2").to_f32());
  for (kernels::Isa isa : testing::all_isas()) {
    if (!kernels::isa_supported(isa)) continue;
    WeightStorePacked weights(padded.weights, DType::F32);
    ThreadPool pool(2);
    Arena arena;
    const TensorMap got = run_plan(*Plan::build(padded.graph, weights, PlanOptions{DType::F32, isa, pool.threads(), {}}), padded.inputs, arena, pool);
    for (const char* y : {"y0", "y1"}) EXPECT_TRUE(all_close(got.at(y), b.at(y), testing::kAtol, testing::kRtol)) << kernels::isa_name(isa) << " " << y;
    EXPECT_TRUE(all_close(rows(got.at("y2"), 4), b.at("y2").to_f32(), testing::kAtol, testing::kRtol)) << kernels::isa_name(isa);
  }
}

std::vector<Case> cases() {
  std::vector<Case> out;
  for (const char* task : {"robotwin", "libero"})
    for (const char* preset : {"tiny", "small"})
      for (kernels::Isa isa : testing::all_isas())
        for (DType dtype : {DType::F32, DType::BF16}) out.push_back({preset, isa, dtype, task});
  return out;
}

// tiny_avx2_f32 (the RoboTwin layout, as before tasks existed), tiny_libero_avx2_f32.
INSTANTIATE_TEST_SUITE_P(All, PlanTest, ::testing::ValuesIn(cases()), [](const ::testing::TestParamInfo<Case>& info) {
  return info.param.preset + (info.param.task == "robotwin" ? "" : "_" + info.param.task) + "_" +
         std::string(kernels::isa_name(info.param.isa)) + "_" + std::string(dtype_name(info.param.dtype));
});

// Pages of [p, p + bytes) that are not resident, from mincore: the arena's own pages, so the count does not
// depend on what earlier tests in the same process freed (freed memory may be reused already resident).
size_t missing_pages(const void* p, size_t bytes) {
  const uintptr_t page = uintptr_t(::sysconf(_SC_PAGESIZE));
  const uintptr_t begin = reinterpret_cast<uintptr_t>(p) / page * page;
  const size_t pages = (reinterpret_cast<uintptr_t>(p) + bytes - begin + page - 1) / page;
  std::vector<unsigned char> resident(pages);
  if (::mincore(reinterpret_cast<void*>(begin), pages * page, resident.data()) != 0) return pages;
  size_t missing = 0;
  for (unsigned char r : resident) missing += (r & 1) == 0;
  return missing;
}

// A session reserves its arenas when created; Arena::reserve touches the memory then, so a first run does
// not page-fault hundreds of MB of arena (base: 184 MB for the prologue).
TEST(ArenaTest, ReserveTouchesTheMemory) {
  Arena arena(64 << 20, 1 << 20);
  EXPECT_EQ(missing_pages(arena.data(), 64 << 20), 0u) << "of the 64 MB arena";
  EXPECT_EQ(missing_pages(arena.scratch(), 4 << 20), 0u) << "of the 4 MB of scratch";
  EXPECT_EQ(std::to_integer<int>(arena.data()[(64 << 20) - 1]), 0);
}

}  // namespace
}  // namespace wam
