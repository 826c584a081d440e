// The profiler: calls > steps > ops nest on the caller's track, ops carry their node's FLOPs, the summary
// counts what ran, the Chrome trace parses with the fields viewers need, a full buffer drops and says so,
// recording allocates nothing, and a profiled run computes the same bits as an unprofiled one.
// Its own binary: it replaces the global operator new to count allocations.
#include "engine/profiler.h"

#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <new>
#include <set>
#include <thread>

#include "engine/arena.h"
#include "engine/plan.h"
#include "engine/reference_executor.h"
#include "graph/pipeline.h"
#include "importer/export.h"
#include "importer/synth.h"
#include "tests/kernels/kernel_test_util.h"
#include "tests/test_util.h"

#include "tests/allocation_counter.h"

namespace wam {
namespace {

using testing::random_floats;

// A block small enough to read: two GEMMs with an activation, a residual, attention over four heads and a
// norm. Wide enough that the GEMMs (N = 128: 8 panels) and the attention (4 heads) split over two threads.
Graph block_graph() {
  Graph g("block");
  const ValueId x = g.add_input("x", DType::F32, {16, 64});
  ValueId h = g.add_node(Op::Linear, "fc1", {x, g.add_weight("w1", {128, 64}), g.add_weight("b1", {128})});
  h = g.add_node(Op::GeluTanh, "act", {h});
  h = g.add_node(Op::Linear, "fc2", {h, g.add_weight("w2", {64, 128})});
  h = g.add_node(Op::Add, "residual", {h, x});
  const ValueId q = g.add_node(Op::Linear, "q", {h, g.add_weight("wq", {64, 64})});
  const ValueId k = g.add_node(Op::Linear, "k", {h, g.add_weight("wk", {64, 64})});
  const ValueId v = g.add_node(Op::Linear, "v", {h, g.add_weight("wv", {64, 64})});
  h = g.add_node(Op::Attention, "attn", {q, k, v}, Attrs().set("heads", 4).set("head_dim", 16));
  h = g.add_node(Op::RMSNorm, "norm", {h, g.add_weight("norm_w", {64})}, Attrs().set("eps", 1e-6));
  g.add_output("y", h);
  return g;
}

TensorMap random_weights(const Graph& g) {
  TensorMap w;
  uint32_t seed = 1;
  for (ValueId id : g.weights()) w[g.value(id).name] = Tensor::from_f32(g.value(id).shape, random_floats(size_t(numel(g.value(id).shape)), seed++));
  return w;
}

// A plan with its session memory; inputs are deterministic, so two runs compute the same bits.
struct Session {
  Session(const Graph& graph, const TensorMap& weight_map, int threads)
      : store(weight_map, DType::F32), pool(threads),
        plan(Plan::build(graph, store, PlanOptions{DType::F32, kernels::best_isa(), threads, {}})),
        arena(plan->arena_bytes(), plan->scratch_floats_per_thread() * size_t(threads)) {
    uint32_t seed = 100;
    for (const auto& [name, slot] : plan->inputs()) {
      std::byte* at = arena.data() + slot.offset;
      if (slot.dtype == DType::F32) {
        const std::vector<float> values = random_floats(size_t(numel(slot.shape)), seed++);
        std::memcpy(at, values.data(), slot.bytes());
      } else {
        std::memset(at, 1, slot.bytes());  // masks: everything visible
      }
    }
    inputs.assign(arena.data(), arena.data() + plan->arena_bytes());
  }
  // Restores the inputs (in-place steps may have overwritten them), runs, and returns every output's bytes.
  std::vector<std::byte> run(Profiler* profiler) {
    std::memcpy(arena.data(), inputs.data(), inputs.size());
    plan->run(arena.data(), arena.scratch(), pool, nullptr, profiler);
    std::vector<std::byte> out;
    for (const auto& [name, slot] : plan->outputs())
      out.insert(out.end(), arena.data() + slot.offset, arena.data() + slot.offset + slot.bytes());
    return out;
  }

  WeightStorePacked store;
  ThreadPool pool;
  std::unique_ptr<Plan> plan;
  Arena arena;
  std::vector<std::byte> inputs;
};

struct Block {
  Graph graph = block_graph();
  TensorMap weights = random_weights(graph);
};

bool contains(const ProfileEvent& outer, const ProfileEvent& inner) {
  return outer.begin_ns <= inner.begin_ns && inner.end_ns <= outer.end_ns;
}

std::vector<ProfileEvent> of_kind(const Profiler& p, ProfileKind kind) {
  std::vector<ProfileEvent> out;
  for (const ProfileEvent& e : p.events())
    if (e.kind == kind) out.push_back(e);
  return out;
}

// `calls` policy calls of two steps each, the way a session records them.
void profile_calls(Session& s, Profiler& p, int calls) {
  for (int c = 0; c < calls; ++c) {
    ProfileScope call(&p, ProfileKind::call, "run_fixed");
    for (const char* label : {"preview", "K2.i1"}) {
      ProfileScope step(&p, ProfileKind::step, label, s.plan->name().c_str());
      s.run(&p);
    }
  }
}

TEST(Profiler, OpsNestInStepsAndStepsInCallsOnTheCallersTrack) {
  Block b;
  Session s(b.graph, b.weights, 2);
  Profiler p;
  profile_calls(s, p, 3);
  const auto calls = of_kind(p, ProfileKind::call), steps = of_kind(p, ProfileKind::step), ops = of_kind(p, ProfileKind::op);
  ASSERT_EQ(calls.size(), 3u);
  ASSERT_EQ(steps.size(), 6u);
  ASSERT_EQ(ops.size(), 6 * s.plan->stats().steps);
  const uint16_t caller = calls[0].thread;
  EXPECT_STREQ(p.threads()[caller].name, "caller");
  for (const ProfileEvent& step : steps) {
    EXPECT_EQ(step.thread, caller);
    int parents = 0;
    for (const ProfileEvent& call : calls) parents += contains(call, step);
    EXPECT_EQ(parents, 1) << step.name;
    size_t inside = 0;
    for (const ProfileEvent& op : ops) inside += contains(step, op);
    EXPECT_EQ(inside, s.plan->stats().steps) << step.name;  // every op of its run, none of another
  }
  for (const ProfileEvent& op : ops) {
    EXPECT_EQ(op.thread, caller) << op.name;
    int parents = 0;
    for (const ProfileEvent& step : steps) parents += contains(step, op);
    EXPECT_EQ(parents, 1) << op.name;
  }
  // Chunks a worker ran (if it took any before the caller did: that depends on the host) are on the worker's
  // track, inside the op event of the same node.
  for (const ProfileEvent& chunk : of_kind(p, ProfileKind::chunk)) {
    EXPECT_NE(chunk.thread, caller);
    EXPECT_STREQ(p.threads()[chunk.thread].name, "worker 1");
    EXPECT_EQ(chunk.chunk, 1);
    int parents = 0;
    for (const ProfileEvent& op : ops) parents += std::strcmp(op.name, chunk.name) == 0 && contains(op, chunk);
    EXPECT_EQ(parents, 1) << chunk.name;
  }
}

// A GEMM long enough (0.25 GFLOP a half) that the pool's worker wakes and takes its half before the caller
// is done with its own and takes it over; on a busy host that may still fail, so up to 20 runs.
TEST(Profiler, AWorkerRecordsTheChunkItRanOfAPlanStep) {
  Graph g("wide");
  const ValueId x = g.add_input("x", DType::F32, {256, 1024});
  g.add_output("y", g.add_node(Op::Linear, "wide_gemm", {x, g.add_weight("w", {1024, 1024})}));
  Session s(g, random_weights(g), 2);
  Profiler p;
  for (int run = 0; run < 20 && of_kind(p, ProfileKind::chunk).empty(); ++run) s.run(&p);
  const auto ops = of_kind(p, ProfileKind::op), chunks = of_kind(p, ProfileKind::chunk);
  ASSERT_EQ(chunks.size(), 1u) << "the worker never took its chunk in " << ops.size() << " runs";
  const ProfileEvent& op = ops.back();  // the run the worker took part in
  EXPECT_STREQ(chunks[0].name, "wide_gemm");
  EXPECT_STREQ(chunks[0].detail, "Linear");
  EXPECT_EQ(chunks[0].chunk, 1);
  EXPECT_STREQ(p.threads()[chunks[0].thread].name, "worker 1");
  EXPECT_NE(chunks[0].thread, op.thread);
  EXPECT_TRUE(contains(op, chunks[0]));
  EXPECT_EQ(p.summary()["threads"][chunks[0].thread]["chunks"].get<int>(), 1);
}

TEST(Profiler, OpsCarryTheirNodesFlopsAndKind) {
  Block b;
  Session s(b.graph, b.weights, 2);
  Profiler p;
  s.run(&p);
  int64_t total = 0;
  std::set<std::string> seen;
  for (const ProfileEvent& e : of_kind(p, ProfileKind::op)) {
    const Node* node = nullptr;
    for (const Node& n : b.graph.nodes())
      if (n.name == e.name) node = &n;
    ASSERT_NE(node, nullptr) << e.name;
    EXPECT_EQ(e.flops, node_flops(b.graph, *node)) << e.name;
    EXPECT_EQ(std::string(e.detail), op_name(node->op)) << e.name;
    EXPECT_STREQ(e.plan, "block");
    total += e.flops;
    seen.insert(e.name);
  }
  EXPECT_EQ(seen.size(), b.graph.nodes().size());
  EXPECT_EQ(total, s.plan->stats().flops);
  // fc1: 2 * M * N * K.
  const nlohmann::json summary = p.summary();
  EXPECT_EQ(summary["ops"]["Attention"]["flops"].get<int64_t>(), 4 * 16 * 16 * 64);
  const int64_t gemm = 2 * 16 * 128 * 64 + 2 * 16 * 64 * 128 + 3 * 2 * 16 * 64 * 64;
  const nlohmann::json& linear = summary["ops"]["Linear"];
  EXPECT_EQ(linear["flops"].get<int64_t>(), gemm);
  EXPECT_EQ(linear["count"].get<int64_t>(), 5);
  EXPECT_DOUBLE_EQ(linear["gflops"].get<double>(), double(gemm) / (linear["total_ms"].get<double>() * 1e6));
}

TEST(Profiler, SummaryCountsEveryStepOfEveryRun) {
  Block b;
  Session s(b.graph, b.weights, 2);
  Profiler p;
  const int calls = 4, runs = 2 * calls;
  profile_calls(s, p, calls);
  const nlohmann::json summary = p.summary();
  int64_t op_count = 0;
  for (const auto& [kind, t] : summary["ops"].items()) op_count += t["count"].get<int64_t>();
  EXPECT_EQ(op_count, int64_t(s.plan->stats().steps) * runs);
  ASSERT_EQ(summary["plan_steps"].size(), s.plan->stats().steps);
  double previous = 1e300;
  for (const nlohmann::json& step : summary["plan_steps"]) {
    EXPECT_EQ(step["count"].get<int>(), runs) << step["name"];
    EXPECT_EQ(step["plan"], "block");
    EXPECT_LE(step["total_ms"].get<double>(), previous) << "slowest first";
    previous = step["total_ms"].get<double>();
  }
  for (const char* label : {"preview", "K2.i1"}) {
    EXPECT_EQ(summary["steps"][label]["count"].get<int>(), calls) << label;
    EXPECT_EQ(summary["steps"][label]["flops"].get<int64_t>(), calls * s.plan->stats().flops) << label;
  }
  const nlohmann::json& call = summary["calls"]["run_fixed"];
  EXPECT_EQ(call["count"].get<int>(), calls);
  EXPECT_EQ(call["flops"].get<int64_t>(), runs * s.plan->stats().flops);
  EXPECT_LE(call["min_ms"].get<double>(), call["mean_ms"].get<double>());
  EXPECT_LE(call["mean_ms"].get<double>(), call["max_ms"].get<double>());
  EXPECT_EQ(summary["dropped"].get<int>(), 0);
  EXPECT_FALSE(summary.contains("warning"));
  EXPECT_EQ(summary["events"].get<size_t>(), p.recorded());
}

TEST(Profiler, ChromeTraceParsesWithTheFieldsViewersRead) {
  Block b;
  Session s(b.graph, b.weights, 2);
  Profiler p;
  profile_calls(s, p, 2);
  testing::TempDir dir;
  const auto path = dir / "trace.json";
  { std::ofstream(path) << "an older trace"; }  // replaced whole
  p.write_chrome_trace(path);
  std::ifstream in(path);
  const nlohmann::json trace = nlohmann::json::parse(in);
  ASSERT_TRUE(trace["traceEvents"].is_array());
  std::map<int64_t, std::string> thread_names;
  std::set<int64_t> tids;
  size_t complete = 0;
  std::map<std::string, size_t> by_cat;
  for (const nlohmann::json& e : trace["traceEvents"]) {
    if (e["ph"] == "M") {
      if (e["name"] == "thread_name") thread_names[e["tid"].get<int64_t>()] = e["args"]["name"];
      continue;
    }
    ASSERT_EQ(e["ph"], "X");
    for (const char* field : {"name", "cat", "ts", "dur", "pid", "tid", "args"}) ASSERT_TRUE(e.contains(field)) << field << " in " << e.dump();
    EXPECT_GE(e["dur"].get<double>(), 0.0);
    tids.insert(e["tid"].get<int64_t>());
    ++by_cat[e["cat"].get<std::string>()];
    if (e["cat"] != "chunk") {
      EXPECT_TRUE(e["args"].contains("flops") && e["args"].contains("gflops")) << e.dump();
      EXPECT_GT(e["args"]["flops"].get<int64_t>(), 0) << e.dump();
    }
    ++complete;
  }
  EXPECT_EQ(complete, p.recorded());
  EXPECT_EQ(by_cat["call"], 2u);
  EXPECT_EQ(by_cat["step"], 4u);
  EXPECT_EQ(by_cat["op"], 4 * s.plan->stats().steps);
  for (int64_t tid : tids) EXPECT_TRUE(thread_names.count(tid)) << "no thread_name for tid " << tid;
  // ts and dur are microseconds: the first op's match its event.
  const ProfileEvent first = of_kind(p, ProfileKind::op).front();
  bool found = false;
  for (const nlohmann::json& e : trace["traceEvents"])
    if (e["ph"] == "X" && e["cat"] == "op" && e["name"] == first.name && !found) {
      found = true;
      EXPECT_NEAR(e["ts"].get<double>(), double(first.begin_ns) / 1e3, 1e-3);
      EXPECT_NEAR(e["dur"].get<double>(), double(first.end_ns - first.begin_ns) / 1e3, 1e-3);
    }
  EXPECT_TRUE(found);
  // Nothing but the trace is left in the directory (the temporary file was renamed).
  size_t files = 0;
  for (const auto& entry : std::filesystem::directory_iterator(dir.path())) ++files, (void)entry;
  EXPECT_EQ(files, 1u);
}

TEST(Profiler, TraceErrorsNameThePath) {
  Profiler p;
  testing::TempDir dir;
  const auto path = dir / "missing-dir" / "trace.json";
  EXPECT_TRUE(testing::throws_with([&] { p.write_chrome_trace(path); }, {path.string()}));
}

TEST(Profiler, AFullBufferDropsEventsAndSaysSo) {
  Block b;
  Session s(b.graph, b.weights, 1);  // one thread: no chunks, so a run records exactly one event per step
  const size_t per_run = s.plan->stats().steps;

  Profiler p(8);
  const ProfileEvent* buffer = p.events().data();
  s.run(&p);
  s.run(&p);
  EXPECT_EQ(p.recorded(), 8u);
  EXPECT_EQ(p.dropped(), 2 * per_run - 8);
  EXPECT_EQ(p.events().data(), buffer) << "the buffer must never be reallocated";
  const nlohmann::json summary = p.summary();
  EXPECT_EQ(summary["dropped"].get<size_t>(), 2 * per_run - 8);
  EXPECT_NE(summary["warning"].get<std::string>().find("dropped"), std::string::npos);
  testing::TempDir dir;
  p.write_chrome_trace(dir / "trace.json");
  std::ifstream in(dir / "trace.json");
  EXPECT_EQ(nlohmann::json::parse(in)["otherData"]["dropped_events"].get<size_t>(), 2 * per_run - 8);

  p.clear();
  EXPECT_EQ(p.recorded(), 0u);
  EXPECT_EQ(p.dropped(), 0u);
  s.run(&p);
  EXPECT_EQ(p.recorded(), 8u);
}

TEST(Profiler, ThreadsBeyondTheTrackTableAreDroppedAndCounted) {
  Profiler p;
  const size_t extra = 3;
  for (size_t i = 0; i < Profiler::kMaxThreads + extra; ++i)
    std::thread([&] {
      ProfileScope scope(&p, ProfileKind::call, "thread");
    }).join();
  EXPECT_EQ(p.threads().size(), Profiler::kMaxThreads);
  EXPECT_EQ(p.recorded(), Profiler::kMaxThreads);
  EXPECT_EQ(p.dropped(), extra);
}

TEST(Profiler, PoolWorkersRecordOnTheirOwnNamedTracks) {
  ThreadPool pool(2);
  Profiler p;
  // Chunk 0 (the caller's) sleeps long enough that the worker, not the caller, takes chunk 1.
  pool.parallel_for(2, [&](int64_t, int64_t, int chunk) {
    ProfileEvent e;
    e.kind = ProfileKind::chunk;
    e.name = "chunk";
    e.chunk = chunk;
    e.begin_ns = p.now();
    if (chunk == 0) std::this_thread::sleep_for(std::chrono::milliseconds(100));
    e.end_ns = p.now();
    p.record(e);
  });
  ASSERT_EQ(p.threads().size(), 2u);
  for (const ProfileEvent& e : p.events()) {
    const Profiler::Thread& t = p.threads()[e.thread];
    EXPECT_STREQ(t.name, e.chunk == 0 ? "caller" : "worker 1") << e.chunk;
  }
  EXPECT_NE(p.threads()[0].os_tid, p.threads()[1].os_tid);
  const nlohmann::json summary = p.summary();
  ASSERT_EQ(summary["threads"].size(), 2u);
  EXPECT_EQ(summary["threads"][0]["chunks"].get<int>() + summary["threads"][1]["chunks"].get<int>(), 2);
}

TEST(Profiler, RecordingAllocatesNothing) {
#ifdef WAM_SANITIZER_BUILD
  GTEST_SKIP() << "operator new is the sanitizer's in this build";
#else
  Block b;
  Session s(b.graph, b.weights, 2);
  Profiler p;
  profile_calls(s, p, 1);  // warms the plan's and the threads' first-use state
  const long before = testing::allocation_count();
  for (int i = 0; i < 10; ++i) {
    ProfileScope call(&p, ProfileKind::call, "run_fixed");
    ProfileScope step(&p, ProfileKind::step, "preview");
    s.plan->run(s.arena.data(), s.arena.scratch(), s.pool, nullptr, &p);
  }
  EXPECT_EQ(testing::allocation_count() - before, 0);
  EXPECT_EQ(p.dropped(), 0u);
#endif
}

// The real plans of a synthesized model (prologue, a denoising step, the scheduler), two threads: profiling
// changes no bit of any output.
TEST(Profiler, ProfiledRunsComputeTheSameBits) {
  testing::TempDir dir;
  SynthOptions options;
  options.preset = "tiny";
  synthesize_export(dir / "export", options);
  const Export model = load_export(dir / "export");
  const Evaluator evaluate = [](const Graph& g, const TensorMap& w, const TensorMap& in) { return run_reference(g, w, in); };
  const CompiledModel m = compile_model(model.config, model.student_graphs(), model.all_weights(), {false, {1}}, evaluate);
  const TensorMap weights = m.resolve_weights();
  Block b;
  for (const Graph* g : std::vector<const Graph*>{&m.prologue, &m.steps.front(), &m.scheduler, &b.graph}) {
    Session s(*g, g == &b.graph ? b.weights : weights, 2);
    const std::vector<std::byte> plain = s.run(nullptr);
    Profiler p;
    const std::vector<std::byte> profiled = s.run(&p);
    EXPECT_EQ(p.recorded() >= s.plan->stats().steps, true) << g->name();
    ASSERT_EQ(plain.size(), profiled.size()) << g->name();
    EXPECT_EQ(std::memcmp(plain.data(), profiled.data(), plain.size()), 0) << g->name();
  }
}

}  // namespace
}  // namespace wam
