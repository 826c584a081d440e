// Policy calls on a compiled bundle with the engine executor. An EngineModel (the bundle, its packed weights
// and one plan per graph) is read-only once loaded and may be shared; an EngineSession owns the memory one
// caller runs in: the prologue's arena (its outputs, the call's context, stay there for the steps to read in
// place), the steps' arena and the thread pool.
#pragma once

#include <filesystem>
#include <memory>
#include <optional>
#include <vector>

#include "engine/arena.h"
#include "engine/plan.h"
#include "runtime/bundle.h"
#include "runtime/call_io.h"
#include "runtime/reference_runner.h"

namespace wam {

struct EngineOptions {
  std::optional<kernels::Isa> isa;          // default: the best this host supports (or WAM_ISA)
  int threads = ThreadPool::default_threads();
};

class EngineModel {
 public:
  static std::shared_ptr<const EngineModel> load(const std::filesystem::path& bundle, const EngineOptions& options);

  const Bundle& bundle() const { return bundle_; }
  const ModelConfig& config() const { return bundle_.config(); }
  kernels::Isa isa() const { return isa_; }
  int threads() const { return threads_; }
  const Plan& prologue() const { return *prologue_; }
  const Plan& scheduler() const { return *scheduler_; }
  const Plan& step(size_t interval) const { return *steps_.at(interval); }
  bool has_teacher() const { return teacher_step_ != nullptr; }
  const Plan& teacher_prologue() const;  // throw wam::Error for a bundle without a teacher
  const Plan& teacher_step() const;
  size_t step_count() const { return steps_.size(); }
  // The plan of the interval (t, r); throws wam::Error if the bundle was compiled without it.
  size_t interval_index(double t, double r) const;

 private:
  explicit EngineModel(Bundle bundle) : bundle_(std::move(bundle)) {}
  Bundle bundle_;
  kernels::Isa isa_ = kernels::Isa::portable;
  int threads_ = 1;
  std::unique_ptr<WeightStorePacked> weights_;
  std::unique_ptr<Plan> prologue_, scheduler_, teacher_prologue_, teacher_step_;
  std::vector<std::unique_ptr<Plan>> steps_;
};

// Wall time of the parts of one call, when asked for.
struct CallTimings {
  double prologue_ms = 0;
  std::vector<double> step_ms;  // one per denoiser evaluation, the preview first
};

class EngineSession {
 public:
  explicit EngineSession(std::shared_ptr<const EngineModel> model);

  // The fixed-budget policy with preview recycling; the budget must be one the bundle was compiled for.
  CallResult run_fixed(const CallInputs& inputs, int budget, CallTimings* timings = nullptr);
  // The parts, for tests and tools: run the prologue for `inputs`, then u(x, t, r) on the current context.
  void run_prologue(const CallInputs& inputs);
  std::vector<float> velocity(const std::vector<float>& x, double t, double r, std::vector<float>* hidden = nullptr);
  // The teacher's instantaneous velocity v(x, t) (bundles converted with --keep-lora), after its prologue.
  void run_teacher_prologue(const CallInputs& inputs);
  std::vector<float> teacher_velocity(const std::vector<float>& x, double t);

 private:
  std::shared_ptr<const EngineModel> model_;
  ThreadPool pool_;
  Arena context_, work_, teacher_context_;
  void write_prologue_inputs(const Plan& prologue, std::byte* arena, const CallInputs& inputs) const;
  std::vector<const void*> externals_;  // the step plans' external inputs, in the prologue's arena
};

}  // namespace wam
