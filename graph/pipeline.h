// The graph compiler: the only place that orders the passes. From the builder's graphs (LoRA as side paths,
// (t, r) as inputs, cross-attention K/V in the step) it makes what a denoising call runs: a prologue once per
// call, one step graph per interval of every candidate budget's schedule (all of the same structure, with
// the interval's constants folded in), and the scheduler.
#pragma once

#include <map>
#include <optional>
#include <string>
#include <vector>

#include "graph/builders/fastwam.h"
#include "graph/model_config.h"
#include "graph/passes/pass.h"

namespace wam {

struct CompileOptions {
  bool keep_lora = false;    // keep y = Wx + s B(Ax) instead of fusing W' = W + sBA
  std::vector<int> budgets;  // candidate budgets; empty: the config's
};

// One (t, r) a step runs at: the preview (1, 0), and (sigma_i, sigma_{i+1}) for i = 0..K-1 of each budget
// (i >= 1 after preview recycling; i = 0 only for the gate baseline, which reruns a complete schedule).
struct Interval {
  double t = 0, r = 0;
  std::string label;  // "preview", "K4.i1" (the first budget that uses it)
};
std::vector<Interval> step_intervals(const ModelConfig& config, const std::vector<int>& budgets);

// The teacher (the base model: no adapters, no interval branch) for the offline labels: its step takes t as
// an input (a reference solver evaluates it anywhere), so nothing is folded per interval.
struct CompiledTeacher {
  Graph prologue{"teacher_prologue"};
  Graph step{"teacher_step"};
};

struct CompiledModel {
  // What depends on the instruction alone (run when it changes; no nodes if nothing does), and the rest of
  // the prologue, which reads the instruction graph's outputs as inputs.
  Graph instruction{"instruction"};
  Graph encoder{"encoder"};  // the canvas's encoder to obs_latent, if the model was given one (no nodes otherwise)
  Graph prologue{"prologue"};
  std::vector<Interval> intervals;
  std::vector<Graph> steps;  // steps[i] runs intervals[i]
  Graph scheduler{"scheduler"};
  // The weights the graphs read. `weight_shapes` names each with its shape; `weight(name)` is its tensor: a view
  // of the given ones (`base_weights`) or, for one the passes derived (LoRA-fused, merged), computed now from
  // its recipe in `derived`, an fp32 copy nothing else keeps (drop it when done: at real size they do not fit
  // in memory all at once).
  std::map<std::string, Shape> weight_shapes;
  TensorMap base_weights;  // the given weights the graphs or the recipes read
  DerivedWeights derived;  // the recipes of the derived weights the graphs read, and of those they read
  Tensor weight(const std::string& name) const { return derived.resolve(name, base_weights); }
  Tensor weight_rows(const std::string& name, int64_t begin, int64_t end) const {  // rows [begin, end) of it
    return derived.resolve_rows(name, base_weights, begin, end);
  }
  TensorMap resolve_weights() const;  // every weight of weight_shapes, computed now: for tests on small models
  std::map<std::string, int64_t> report;
  std::optional<CompiledTeacher> teacher;  // with keep_lora and teacher graphs given
};

// `weights` must hold every weight of `graphs`, the scheduler's included (Export::all_weights()). Each
// stage's effect is in `report`.
// With options.keep_lora, `teacher` (the builder's teacher graphs) is compiled too: the base weights stay in
// the bundle beside the side paths, so one file serves student and teacher.
CompiledModel compile_model(const ModelConfig& config, const ModelGraphs& graphs, const TensorMap& weights,
                            const CompileOptions& options, const Evaluator& evaluate, const ModelGraphs* teacher = nullptr);

// True if two graphs have the same nodes, attributes, value shapes and weights (constants may differ).
bool same_structure(const Graph& a, const Graph& b);

}  // namespace wam
