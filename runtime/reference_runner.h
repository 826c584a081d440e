// Runs policy calls on an imported export with the reference executor: the oracle path that `wam run`
// uses until compiled bundles exist (and keeps afterwards as `--reference`).
#pragma once

#include "base/tensor.h"
#include "importer/export.h"
#include "runtime/call_io.h"
#include "runtime/schedule.h"

namespace wam {

struct CallResult {
  Tensor action, action_normalized, preview;  // [H, A] F32
  int budget = 0;
  int evaluations = 0;
};

// The outputs of a call from its rollout: x0 and the preview as [H, A], the action denormalized with `stats`.
CallResult call_result(const Rollout& rollout, int budget, const ModelConfig& config, const NormStats& stats);

class ReferenceRunner {
 public:
  // `teacher`: the base model without adapters and interval branch (instantaneous velocity).
  explicit ReferenceRunner(const Export& model, bool teacher = false);

  // The per-call prologue: context embedding, video prefix K/V, the action expert's cross-attention K/V.
  TensorMap prologue(const CallInputs& inputs) const;
  // u(x, t, r; c) given the prologue's outputs; `hidden` receives the last block's output if non-null.
  std::vector<float> velocity(const TensorMap& prologue, const std::vector<float>& x, double t, double r,
                              std::vector<float>* hidden = nullptr) const;
  // The fixed-budget policy with preview recycling.
  CallResult run_fixed(const CallInputs& inputs, int budget) const;

  const Export& model() const { return model_; }
  const ModelGraphs& graphs() const { return graphs_; }

 private:
  const Export& model_;
  ModelGraphs graphs_;
};

}  // namespace wam
