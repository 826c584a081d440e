// The embedding API: load a compiled bundle (.wamb) once, run AnyStep policy calls from any number of sessions.
//
// A caller may rely on:
// - Model::load maps and validates the bundle (format version, manifest checksum, every graph) and binds the
//   kernels of this CPU; a Model is read-only afterwards and may be shared by sessions on any threads.
// - A Session owns everything a call writes (arenas, thread pool, scratch). One session runs one call at a
//   time; use one session per thread. After its first call, Session::run makes no heap allocation.
// - Inputs and outputs are caller-owned memory, checked against ModelInfo's shapes: a wrong size, a non-finite
//   input or an unknown policy throws wam::Error naming the tensor or field; nothing aborts.
// See docs/run-io.md for every tensor and docs/embedding.md for a walk-through.
#pragma once

#include <cstdint>
#include <memory>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include "wam/error.h"

namespace wam {

class EngineModel;
class EngineSession;
class Profiler;

struct ModelOptions {
  std::string isa;  // "" = the best this CPU supports (or $WAM_ISA); else portable | avx2 | avx512 | avx512bf16 | amx
  int threads = 0;  // threads of each session's pool; 0 = the machine's cores
  // Lock the bundle's pages in memory (mlock) so that memory pressure cannot page the weights out between
  // calls; load throws wam::Error naming RLIMIT_MEMLOCK if the system refuses.
  bool lock_weights = false;
};

struct ModelInfo {
  int64_t horizon = 0, action_dim = 0;                          // noise, action, preview: [horizon, action_dim]
  int64_t text_len = 0, text_dim = 0;                           // text [text_len, text_dim], text_mask [text_len]
  int64_t proprio_dim = 0;                                      // state [proprio_dim]
  int64_t latent_channels = 0, latent_h = 0, latent_w = 0;      // obs_latent [latent_channels, 1, latent_h, latent_w]
  bool has_encoder = false;                                     // camera images can replace obs_latent (Inputs::images)
  int64_t canvas_height = 0, canvas_width = 0;                  // the canvas the images make (0 without a canvas)
  std::vector<std::string> cameras;                             // the images' order (observation.canvas.cameras)
  std::vector<int> budgets;                                     // budgets the scheduler predicts for (benefit rows)
  std::vector<int> compiled_budgets;                            // budgets this bundle can run
  std::vector<std::string> modalities;                          // risk [M], benefit [budgets, M]; empty without a scheduler
  bool has_gate = false;                                        // the gate policy's ECDFs are in the bundle
  bool has_scheduler = false;                                   // the adaptive policy can run
  bool teacher_only = false;                                    // the base model alone (no interval branch, no scheduler)
  std::string default_policy;                                   // what Policy{} runs: "adaptive", or "fixed:K" without a scheduler
  std::string isa;                                              // the kernels bound at load
  int threads = 0;
};

// How a call chooses its budget K (paper Sec. 4.3; appendix D for the gate baseline).
// The default, model_default, is the model's own: adaptive where it has a scheduler, else fixed:K with K its
// largest compiled budget (fixed:10 for the released FastWAM teachers, upstream's evaluation budget).
struct Policy {
  enum class Kind { model_default, adaptive, fixed, gate };
  Kind kind = Kind::model_default;
  int budget = 0;  // Kind::fixed only

  // "default", "adaptive", "fixed:K" or "gate"; throws wam::Error for anything else.
  static Policy parse(std::string_view text);
  std::string name() const;
};

struct RunOptions {
  Policy policy;
  double deadline_ms = 0;          // > 0: run only budgets whose latency measured on this machine fits
  bool allow_nonfinite = false;    // skip the NaN / Inf / overflow checks of inputs and outputs
  Profiler* profiler = nullptr;    // the tools' profiler (engine/profiler.h); null = off
  // Keep what depends on the instruction alone (its embedding MLPs and every layer's cross-attention K/V of
  // its rows) from the session's previous call while the instruction's embeddings are the same, bit for bit.
  // Outputs are bitwise equal either way; false recomputes them every call.
  bool reuse_instruction = true;
};

// One camera frame in caller memory: 8-bit RGB, `height` rows of `width` pixels, rows `row_stride` bytes apart.
struct CameraImage {
  const uint8_t* rgb = nullptr;
  int64_t height = 0, width = 0, row_stride = 0;
};

struct Inputs {
  std::span<const float> noise;        // [H, A], x_1 ~ N(0, I)
  std::span<const float> text;         // [L, text_dim] instruction embeddings
  std::span<const uint8_t> text_mask;  // [L], nonzero = valid token; empty = all valid
  std::span<const float> state;        // [P] proprioception in robot units
  std::span<const float> obs_latent;   // [C, 1, h, w] camera latents
  // Or the camera frames, one per camera in ModelInfo::cameras' order (bundles converted with --vae): the call
  // builds the canvas and encodes it to obs_latent first. Give images or obs_latent, not both.
  std::span<const CameraImage> images;
  std::span<const uint8_t> frames;     // [3, frame_height, frame_width, 3] RGB, oldest first (gate policy only)
  int64_t frame_height = 0, frame_width = 0;
};

struct Outputs {
  // Caller-owned buffers; `action` is required, an empty optional span is not written.
  std::span<float> action;             // [H, A] in robot units
  std::span<float> action_normalized;  // [H, A] optional: the denoised x_0
  std::span<float> preview;            // [H, A] optional: x0_hat = x_1 - u(x_1, 1, 0)
  std::span<float> risk;               // [M] optional: the scheduler's rho (adaptive; zeros otherwise)
  std::span<float> benefit;            // [budgets, M] optional: the scheduler's S (adaptive; zeros otherwise)
  std::span<uint8_t> canvas;           // [canvas_height, canvas_width, 3] optional: the canvas the images made
  std::span<float> obs_latent;         // [C, 1, h, w] optional: the images' latent (replaying it as input is bitwise the same call)

  // Written by every call.
  int budget = 0;                  // K run
  int requested_budget = 0;        // K the policy chose before the deadline
  bool deadline_lowered = false;   // budget < requested_budget because of deadline_ms
  int evaluations = 0;             // denoiser evaluations made (K for adaptive / fixed; 1 + N for gate with N > 1)
  Policy policy;                   // the policy the call ran (model_default resolved to the model's own)
  double prologue_ms = 0, scheduler_ms = 0, call_ms = 0;
  bool instruction_reused = false;  // the instruction's stage was kept from the session's previous call
  double instruction_ms = 0;        // the part of prologue_ms spent on the instruction's stage (0 if reused)
  double canvas_ms = 0, encoder_ms = 0;  // building the canvas and encoding it (calls with images; in call_ms)
  std::vector<double> step_ms;     // one per evaluation, the preview first (its capacity is reused)
};

class Model {
 public:
  static std::shared_ptr<const Model> load(const std::string& path, const ModelOptions& options = {});
  const ModelInfo& info() const { return info_; }
  const EngineModel& engine() const { return *engine_; }

  explicit Model(std::shared_ptr<const EngineModel> engine);  // use load()
  ~Model();

 private:
  std::shared_ptr<const EngineModel> engine_;
  ModelInfo info_;
};

class Session {
 public:
  explicit Session(std::shared_ptr<const Model> model);
  ~Session();
  Session(Session&&) noexcept;
  Session& operator=(Session&&) noexcept;

  // One policy call: writes `outputs` (see Outputs). Throws wam::Error for bad inputs or options.
  void run(const Inputs& inputs, Outputs& outputs, const RunOptions& options = {});

 private:
  std::shared_ptr<const Model> model_;
  std::unique_ptr<EngineSession> session_;
};

}  // namespace wam
