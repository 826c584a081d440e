// What a policy call needs of a model, whichever executor runs it: the per-call prologue, the flow map
// u(x, t, r; c) and the risk-benefit scheduler. The engine (compiled plans, runtime/engine_runner.h) and the
// reference executor (runtime/reference_runner.h) implement it, so that the policy (runtime/policy_runner.h)
// is written once and the two are compared call for call.
#pragma once

#include "graph/model_config.h"
#include "importer/export.h"
#include "wam/wam.hpp"

namespace wam {

class Denoiser {
 public:
  virtual ~Denoiser() = default;
  virtual const ModelConfig& config() const = 0;
  virtual const NormStats& stats() const = 0;
  // Whether the interval (t, r) can be evaluated (a bundle has only its budgets' intervals compiled).
  virtual bool has_interval(double t, double r) const = 0;

  // What a prologue did with the instruction's stage (graph/passes/instruction_split.h).
  struct InstructionUse {
    bool reused = false;  // kept from the previous call (the same instruction, reuse allowed)
    double ms = 0;        // spent computing it
  };
  // The call's context from validated inputs; `state_normalized` [P] is stats()-normalized proprio.
  virtual InstructionUse prologue(const Inputs& inputs, const float* state_normalized, bool reuse_instruction) = 0;
  // u(x, t, r; c) [H, A] into `u`, and the last block's output [H, hidden] into `hidden` if non-null.
  virtual void velocity(const float* x, double t, double r, float* u, float* hidden) = 0;
  // The scheduler on the preview's features (docs/fastwam.md): risk [M], benefit [B, M].
  virtual void scheduler(const float* hidden, const float* velocity, const float* state_normalized, const Inputs& inputs,
                         float* risk, float* benefit) = 0;
};

}  // namespace wam
