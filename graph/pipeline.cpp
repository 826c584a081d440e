#include "graph/pipeline.h"

#include <algorithm>
#include <set>

#include "base/error.h"
#include "graph/passes/constant_folding.h"
#include "graph/schedule.h"
#include "graph/passes/dead_code.h"
#include "graph/passes/fusion.h"
#include "graph/passes/hoisting.h"
#include "graph/passes/lora_fusion.h"

namespace wam {
namespace {

// Drops weights no graph reads (base tensors replaced by fused or merged ones).
TensorMap used_weights(const TensorMap& all, std::initializer_list<const Graph*> fixed, const std::vector<Graph>& steps) {
  std::set<std::string> names;
  auto collect = [&](const Graph& g) {
    for (ValueId id : g.weights()) names.insert(g.value(id).name);
  };
  for (const Graph* g : fixed) collect(*g);
  for (const Graph& g : steps) collect(g);
  TensorMap out;
  for (const std::string& name : names) {
    auto it = all.find(name);
    if (it == all.end()) fail("compiler: weight '", name, "' is read by a graph but was never provided");
    out[name] = it->second;
  }
  return out;
}

}  // namespace

std::vector<Interval> step_intervals(const ModelConfig& config, const std::vector<int>& budgets) {
  std::vector<Interval> out = {{1.0, 0.0, "preview"}};
  for (int k : budgets) {
    const std::vector<double> s = schedule_sigmas(k, config.shift);
    for (int i = 0; i < k; ++i) {  // i = 0: (1, sigma_1), the gate baseline's complete N-step run
      const bool seen = std::any_of(out.begin(), out.end(), [&](const Interval& v) { return v.t == s[i] && v.r == s[i + 1]; });
      if (!seen) out.push_back({s[i], s[i + 1], cat("K", k, ".i", i)});
    }
  }
  return out;
}

bool same_structure(const Graph& a, const Graph& b) {
  if (a.nodes().size() != b.nodes().size() || a.values().size() != b.values().size()) return false;
  for (size_t i = 0; i < a.values().size(); ++i) {
    const Value& x = a.values()[i];
    const Value& y = b.values()[i];
    if (x.name != y.name || x.role != y.role || x.shape != y.shape || x.dtype != y.dtype) return false;
  }
  for (size_t i = 0; i < a.nodes().size(); ++i) {
    const Node& x = a.nodes()[i];
    const Node& y = b.nodes()[i];
    if (x.op != y.op || x.inputs != y.inputs || x.output != y.output || x.attrs.scalars != y.attrs.scalars ||
        x.attrs.lists != y.attrs.lists)
      return false;
  }
  return a.outputs() == b.outputs();
}

CompiledModel compile_model(const ModelConfig& config, const ModelGraphs& graphs, const TensorMap& weights,
                            const CompileOptions& options, const Evaluator& evaluate, const ModelGraphs* teacher) {
  CompiledModel m;
  TensorMap all = weights;
  PassContext ctx;
  ctx.weights = &all;
  ctx.evaluate = evaluate;
  Graph prologue = graphs.prologue, step = graphs.step;

  // 1. LoRA first: fused projections are plain Linears that every later pass understands.
  if (!options.keep_lora) {
    run_lora_fusion(prologue, ctx);
    run_lora_fusion(step, ctx);
  }
  // 2. Hoisting before folding: the moved cross-attention K/V must not be folded per interval.
  run_hoisting(prologue, step, ctx);
  // 3. The prologue: its video expert runs at t = 0, a constant, so its time conditioning folds too.
  run_constant_folding(prologue, ctx);
  run_dead_code_elimination(prologue, ctx);
  run_cse(prologue, ctx);
  run_fusion(prologue, ctx);
  // 4. One step per interval: fold (t, r), then fuse (the modulation vectors are constants by now).
  m.intervals = step_intervals(config, options.budgets.empty() ? config.budgets : options.budgets);
  for (const Interval& interval : m.intervals) {
    Graph s = step;
    PassContext local = ctx;  // the per-interval reports are summed below, once
    local.report.clear();
    TensorMap bind = {{"t", Tensor::from_f32({1}, {float(interval.t)})}};
    // A teacher's step never reads r (no interval branch), and the passes before have dropped the input.
    if (const ValueId id = s.find("r"); id >= 0 && s.value(id).role == Role::Input) bind["r"] = Tensor::from_f32({1}, {float(interval.r)});
    run_constant_folding(s, local, bind);
    run_dead_code_elimination(s, local);
    run_cse(s, local);
    run_fusion(s, local);
    if (!m.steps.empty() && !same_structure(s, m.steps.front()))
      fail("compiler: the step for interval ", interval.label, " differs in structure from the preview's");
    if (m.steps.empty())
      for (const auto& [key, value] : local.report) ctx.report["step." + key] = value;
    m.steps.push_back(std::move(s));
  }
  // 5. The scheduler, if the model has one (a teacher-only model has not: its graph stays empty).
  m.scheduler = graphs.scheduler;
  if (config.has_scheduler) {
    run_cse(m.scheduler, ctx);
    run_fusion(m.scheduler, ctx);
  }

  // 6. The teacher, from the same weights: hoisted and fused, with t left as an input.
  if (options.keep_lora && teacher) {
    CompiledTeacher t{teacher->prologue, teacher->step};
    PassContext tctx = ctx;
    tctx.report.clear();
    run_hoisting(t.prologue, t.step, tctx);
    for (Graph* g : {&t.prologue, &t.step}) {
      run_constant_folding(*g, tctx);
      run_dead_code_elimination(*g, tctx);
      run_cse(*g, tctx);
      run_fusion(*g, tctx);
    }
    m.teacher = std::move(t);
  }

  std::vector<Graph> step_like = m.steps;
  if (m.teacher) step_like.push_back(m.teacher->step), step_like.push_back(m.teacher->prologue);
  m.weights = used_weights(all, {&prologue, &m.scheduler}, step_like);
  m.prologue = std::move(prologue);
  m.report = ctx.report;
  m.report["intervals"] = static_cast<int64_t>(m.intervals.size());
  return m;
}

}  // namespace wam
