// Shared by the pass tests: a synthesized tiny (or small) export, in the RoboTwin (or LIBERO) layout, its
// graphs, and a reference-executor evaluator, so that each pass is checked numerically before and after on the
// real model's graphs.
#pragma once

#include <gtest/gtest.h>

#include "engine/reference_executor.h"
#include "graph/passes/pass.h"
#include "importer/export.h"
#include "importer/synth.h"
#include "runtime/call_io.h"
#include "runtime/reference_runner.h"
#include "tests/test_util.h"

namespace wam::testing {

struct PassFixture {
  explicit PassFixture(const std::string& preset = "tiny", const std::string& task = "robotwin") {
    SynthOptions options;
    options.preset = preset;
    options.task = task;
    synthesize_export(dir / "export", options);
    model = std::make_unique<Export>(load_export(dir / "export"));
    weights = model->weights;
    ctx.weights = &weights;
    ctx.evaluate = [](const Graph& g, const TensorMap& w, const TensorMap& in) { return run_reference(g, w, in); };
    TensorMap generated;
    inputs = complete_inputs(model->config, {}, 3, generated);
    prologue = ReferenceRunner(*model).prologue(inputs);
  }

  // The step graph's inputs for (t, r) with state x = the noise.
  TensorMap step_inputs(const Graph& step, double t, double r) const {
    TensorMap in;
    for (ValueId id : step.inputs()) {
      const std::string& name = step.value(id).name;
      if (auto it = prologue.find(name); it != prologue.end()) in[name] = it->second;
    }
    in["x"] = inputs.noise;
    in["t"] = Tensor::from_f32({1}, {float(t)});
    in["r"] = Tensor::from_f32({1}, {float(r)});
    return in;
  }

  TempDir dir;
  std::unique_ptr<Export> model;
  TensorMap weights;
  PassContext ctx;
  CallInputs inputs;
  TensorMap prologue;
};

inline int count_ops(const Graph& g, Op op) {
  int n = 0;
  for (const Node& node : g.nodes()) n += node.op == op;
  return n;
}

}  // namespace wam::testing
