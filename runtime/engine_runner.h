// Policy calls on a compiled bundle with the engine executor. An EngineModel (the bundle, its packed weights
// and one plan per graph) is read-only once loaded and may be shared by any number of sessions.
#pragma once

#include <filesystem>
#include <memory>
#include <optional>
#include <vector>

#include "engine/arena.h"
#include "engine/plan.h"
#include "runtime/bundle.h"
#include "runtime/call_io.h"
#include "runtime/rgb_image.h"
#include "runtime/denoiser.h"
#include "runtime/policy_runner.h"

namespace wam {

struct EngineOptions {
  std::optional<kernels::Isa> isa;          // default: the best this host supports (or WAM_ISA)
  int threads = ThreadPool::default_threads();
  // Read the whole bundle into memory at load, so that the first call does not fault its weights in page by
  // page (on base: seconds). Off for tools that only look at the plans (wam inspect).
  bool prefault = true;
  // Lock the bundle in memory (mlock) at load, as llama.cpp's --mlock: on a host under memory pressure the
  // kernel otherwise pages its weights out between calls, and the next call reads them back from disk.
  bool lock_weights = false;
};

class EngineModel {
 public:
  static std::shared_ptr<const EngineModel> load(const std::filesystem::path& bundle, const EngineOptions& options);

  const Bundle& bundle() const { return bundle_; }
  const ModelConfig& config() const { return bundle_.config(); }
  kernels::Isa isa() const { return isa_; }
  int threads() const { return threads_; }
  // The instruction's plan (graph/passes/instruction_split.h), if the bundle has one; the prologue reads its
  // outputs in place.
  bool has_instruction() const { return instruction_ != nullptr; }
  const Plan& instruction() const;  // throws wam::Error for a bundle without one
  const Plan& prologue() const { return *prologue_; }
  // The camera canvas's encoder (bundles converted with --vae): `pixels` in, `obs_latent` out.
  bool has_encoder() const { return encoder_ != nullptr; }
  const Plan& encoder() const;  // throws wam::Error for a bundle without one
  bool has_scheduler() const { return scheduler_ != nullptr; }
  const Plan& scheduler() const;  // throws wam::Error for a model without a scheduler
  const Plan& step(size_t interval) const { return *steps_.at(interval); }
  bool has_teacher() const { return teacher_step_ != nullptr; }
  const Plan& teacher_prologue() const;  // throw wam::Error for a bundle without a teacher
  const Plan& teacher_step() const;
  size_t step_count() const { return steps_.size(); }
  // The plan of the interval (t, r); throws wam::Error if the bundle was compiled without it.
  size_t interval_index(double t, double r) const;
  std::optional<size_t> find_interval(double t, double r) const;

 private:
  explicit EngineModel(Bundle bundle) : bundle_(std::move(bundle)) {}
  Bundle bundle_;
  kernels::Isa isa_ = kernels::Isa::portable;
  int threads_ = 1;
  std::unique_ptr<WeightStorePacked> weights_;
  std::unique_ptr<Plan> instruction_, encoder_, prologue_, scheduler_, teacher_prologue_, teacher_step_;
  std::vector<std::unique_ptr<Plan>> steps_;
};

// One caller's memory and the policy on the engine: the instruction's arena (its outputs stay there from one
// call to the next while the instruction is unchanged: an episode's), the prologue's arena (its outputs, the
// call's context, stay there for the steps to read in place), the steps' and the scheduler's arenas, and the
// thread pool.
class EngineSession final : public Denoiser {
 public:
  explicit EngineSession(std::shared_ptr<const EngineModel> model);
  ~EngineSession() override;

  // One policy call (runtime/policy_runner.h): no heap allocation after the first.
  void run(const Inputs& inputs, Outputs& outputs, const RunOptions& options);

  // The canvas of `images` (one per camera, in the config's order) and its latent, into `canvas` [H, W, 3]
  // and `obs_latent` (in_dim x latent_h x latent_w floats). Throws wam::Error for a bundle without an encoder
  // or a wrong number of images. Times each part into the two counts.
  void encode(std::span<const RgbView> images, uint8_t* canvas, float* obs_latent, double* canvas_ms = nullptr,
              double* encoder_ms = nullptr);

  // Denoiser
  const ModelConfig& config() const override { return model_->config(); }
  const NormStats& stats() const override { return model_->bundle().stats(); }
  bool has_interval(double t, double r) const override { return model_->find_interval(t, r).has_value(); }
  // The instruction's plan unless kept (see RunOptions::reuse_instruction), then the prologue's.
  InstructionUse prologue(const Inputs& inputs, const float* state_normalized, bool reuse_instruction) override;
  void velocity(const float* x, double t, double r, float* u, float* hidden) override;
  void scheduler(const float* hidden, const float* velocity, const float* state_normalized, const Inputs& inputs,
                 float* risk, float* benefit) override;

  // The parts, for tests and tools (these allocate): the prologue for `inputs`, then u(x, t, r) on its context.
  InstructionUse run_prologue(const CallInputs& inputs, bool reuse_instruction = true);
  std::vector<float> velocity(const std::vector<float>& x, double t, double r, std::vector<float>* hidden = nullptr);
  // The teacher's instantaneous velocity v(x, t) (bundles converted with --keep-lora), after its prologue.
  void run_teacher_prologue(const CallInputs& inputs);
  std::vector<float> teacher_velocity(const std::vector<float>& x, double t);

 private:
  std::shared_ptr<const EngineModel> model_;
  ThreadPool pool_;
  Arena context_, work_, scheduler_, teacher_context_;
  Arena instruction_;
  Arena encoder_;                       // the encoder's (bundles with one)
  std::vector<float> obs_latent_;       // a call's latent of its images
  std::vector<uint8_t> canvas_;         // and their canvas, when the caller does not take it
  std::vector<RgbView> image_views_;
  std::vector<std::byte> instruction_key_;  // the instruction plan's inputs at its last run
  bool instruction_valid_ = false;          // instruction_ holds the outputs for instruction_key_
  std::vector<const void*> prologue_externals_;  // the prologue's external inputs, in the instruction's arena
  std::vector<const void*> externals_;  // the step plans' external inputs, in the prologue's arena
  std::vector<uint8_t> context_mask_;  // text mask + the proprio token, of the current call
  std::unique_ptr<PolicyRunner> runner_;
  Profiler* profiler_ = nullptr;        // the current call's
  const void* prologue_input(const std::string& name, const Inputs& inputs, const float* state_normalized) const;
  void write_prologue_inputs(const Plan& plan, std::byte* arena, const Inputs& inputs, const float* state_normalized);
  bool run_instruction(const Inputs& inputs, const float* state_normalized, bool reuse);
};

}  // namespace wam
