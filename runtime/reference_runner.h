// Runs policy calls on an imported export with the reference executor: the oracle that the engine is compared
// with call for call, and what `wam run EXPORT_DIR` uses.
#pragma once

#include <memory>

#include "base/tensor.h"
#include "importer/export.h"
#include "runtime/call_io.h"
#include "runtime/denoiser.h"
#include "runtime/policy_runner.h"

namespace wam {

class ReferenceRunner final : public Denoiser {
 public:
  // `teacher`: the base model without adapters and interval branch (instantaneous velocity).
  explicit ReferenceRunner(const Export& model, bool teacher = false);
  ~ReferenceRunner() override;

  // One policy call (runtime/policy_runner.h), exactly as the engine makes it.
  void run(const Inputs& inputs, Outputs& outputs, const RunOptions& options);

  // The per-call prologue: context embedding, video prefix K/V, the action expert's cross-attention K/V.
  TensorMap prologue(const CallInputs& inputs) const;
  // u(x, t, r; c) given the prologue's outputs; `hidden` receives the last block's output if non-null.
  std::vector<float> velocity(const TensorMap& prologue, const std::vector<float>& x, double t, double r,
                              std::vector<float>* hidden = nullptr) const;

  // Denoiser (the call's context is kept between prologue and velocity)
  const ModelConfig& config() const override { return model_.config; }
  const NormStats& stats() const override { return model_.stats; }
  bool has_interval(double, double) const override { return true; }  // (t, r) are inputs of the uncompiled step
  // The builder's whole prologue, every call: the reference has no instruction stage to keep.
  InstructionUse prologue(const Inputs& inputs, const float* state_normalized, bool reuse_instruction) override;
  void velocity(const float* x, double t, double r, float* u, float* hidden) override;
  void scheduler(const float* hidden, const float* velocity, const float* state_normalized, const Inputs& inputs,
                 float* risk, float* benefit) override;

  const Export& model() const { return model_; }
  const ModelGraphs& graphs() const { return graphs_; }

 private:
  TensorMap prologue_tensors(const Inputs& inputs, const float* state_normalized) const;
  const Export& model_;
  ModelGraphs graphs_;
  TensorMap context_;
  std::unique_ptr<PolicyRunner> runner_;
};

}  // namespace wam
