#include "graph/pipeline.h"

#include <algorithm>
#include <set>

#include "base/error.h"
#include "graph/passes/constant_folding.h"
#include "graph/schedule.h"
#include "graph/passes/dead_code.h"
#include "graph/passes/fusion.h"
#include "graph/passes/hoisting.h"
#include "graph/passes/instruction_split.h"
#include "graph/passes/lora_fusion.h"
#include "graph/passes/weight_layout.h"

namespace wam {
namespace {

// Keeps what the graphs read: each weight's shape, the recipes of the derived ones, and the given weights that
// the graphs or those recipes read (a base tensor replaced by a fused or merged one stays only for its recipe).
void keep_used_weights(CompiledModel& m, const TensorMap& all, const DerivedWeights& derived, const std::vector<const Graph*>& graphs) {
  std::set<std::string> names, base;
  for (const Graph* g : graphs)
    for (ValueId id : g->weights()) names.insert(g->value(id).name);
  m.derived = derived.needed_by(names, base);
  for (const std::string& name : base) {
    auto it = all.find(name);
    if (it == all.end()) fail("compiler: weight '", name, "' is read by a graph or a recipe but was never provided");
    m.base_weights[name] = it->second;
  }
  for (const std::string& name : names)
    m.weight_shapes[name] = m.derived.contains(name) ? m.derived.recipe(name).shape : m.base_weights.at(name).shape();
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
  PassContext ctx;
  ctx.weights = &weights;
  ctx.evaluate = evaluate;
  Graph prologue = graphs.prologue, step = graphs.step;

  // 0. Weights re-laid out by graph nodes (Motus's einsum q/k/v) become derived weights: every later pass, and
  // the plans' GEMMs, then see plain weights.
  run_weight_layout(prologue, ctx);
  run_weight_layout(step, ctx);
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
  // 3b. What reads the instruction alone becomes its own graph (after folding: what is left reading only
  // weights and constants is nothing it must carry).
  m.instruction = run_instruction_split(prologue, graphs.instruction_inputs, ctx);
  run_cse(m.instruction, ctx);
  run_fusion(m.instruction, ctx);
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

  // 5b. The image encoder, if any: nothing to fold per call or per interval, so the generic passes only.
  m.encoder = graphs.encoder;
  if (!m.encoder.nodes().empty()) {
    run_constant_folding(m.encoder, ctx);
    run_dead_code_elimination(m.encoder, ctx);
    run_cse(m.encoder, ctx);
    run_fusion(m.encoder, ctx);
  }

  // 6. The teacher, from the same weights: hoisted and fused, with t left as an input.
  if (options.keep_lora && teacher) {
    CompiledTeacher t{teacher->prologue, teacher->step};
    PassContext tctx = ctx;
    tctx.report.clear();
    run_weight_layout(t.prologue, tctx);
    run_weight_layout(t.step, tctx);
    run_hoisting(t.prologue, t.step, tctx);
    for (Graph* g : {&t.prologue, &t.step}) {
      run_constant_folding(*g, tctx);
      run_dead_code_elimination(*g, tctx);
      run_cse(*g, tctx);
      run_fusion(*g, tctx);
    }
    m.teacher = std::move(t);
  }

  std::vector<const Graph*> graphs_read = {&m.instruction, &prologue, &m.scheduler, &m.encoder};
  for (const Graph& s : m.steps) graphs_read.push_back(&s);
  if (m.teacher) graphs_read.push_back(&m.teacher->step), graphs_read.push_back(&m.teacher->prologue);
  keep_used_weights(m, weights, *ctx.derived, graphs_read);
  m.prologue = std::move(prologue);
  m.report = ctx.report;
  m.report["intervals"] = static_cast<int64_t>(m.intervals.size());
  return m;
}

TensorMap CompiledModel::resolve_weights() const {
  std::set<std::string> names;
  for (const auto& [name, shape] : weight_shapes) names.insert(name);
  return derived.resolve_all(names, base_weights);
}

}  // namespace wam
