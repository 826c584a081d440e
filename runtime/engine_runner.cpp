#include "runtime/engine_runner.h"

#include <algorithm>
#include <chrono>
#include <cstring>

#include "base/error.h"
#include "engine/profiler.h"
#include "runtime/canvas.h"
#include "runtime/policy.h"

namespace wam {

std::shared_ptr<const EngineModel> EngineModel::load(const std::filesystem::path& path, const EngineOptions& options) {
  if (options.threads < 1) fail("--threads: expected a positive number, got ", options.threads);
  auto model = std::shared_ptr<EngineModel>(new EngineModel(Bundle::open(path)));
  model->isa_ = kernels::choose_isa(options.isa);
  model->threads_ = options.threads;
  const Bundle& b = model->bundle_;
  if (options.lock_weights) b.lock();
  if (options.prefault) b.prefault();
  model->weights_ = std::make_unique<WeightStorePacked>(b.plain_weights(), b.gemm_dtype(), &b.packed_weights());
  PlanOptions po{b.gemm_dtype(), model->isa_, options.threads, {}};
  if (b.has_scheduler()) model->scheduler_ = Plan::build(b.scheduler(), *model->weights_, po);
  PlanOptions pro = po;
  if (b.has_instruction()) {
    model->instruction_ = Plan::build(b.instruction(), *model->weights_, po);
    for (const auto& [name, slot] : model->instruction_->outputs()) pro.external_inputs.push_back(name);
  }
  if (b.has_encoder()) model->encoder_ = Plan::build(b.encoder(), *model->weights_, po);
  model->prologue_ = Plan::build(b.prologue(), *model->weights_, pro);
  for (const auto& [name, slot] : model->prologue_->outputs()) po.external_inputs.push_back(name);
  for (size_t i = 0; i < b.intervals().size(); ++i) model->steps_.push_back(Plan::build(b.step(i), *model->weights_, po));
  if (b.has_teacher()) {
    PlanOptions to{b.gemm_dtype(), model->isa_, options.threads, {}};
    model->teacher_prologue_ = Plan::build(b.teacher_prologue(), *model->weights_, to);
    for (const auto& [name, slot] : model->teacher_prologue_->outputs()) to.external_inputs.push_back(name);
    model->teacher_step_ = Plan::build(b.teacher_step(), *model->weights_, to);
  }
  return model;
}

const Plan& EngineModel::scheduler() const {
  if (!scheduler_) fail(bundle_.path().string(), ": has no scheduler (", no_scheduler_reason(config()), ")");
  return *scheduler_;
}

const Plan& EngineModel::instruction() const {
  if (!instruction_) fail(bundle_.path().string(), ": has no instruction stage (nothing of its prologue depends on the instruction alone)");
  return *instruction_;
}

const Plan& EngineModel::encoder() const {
  if (!encoder_)
    fail(bundle_.path().string(), ": has no image encoder (convert the export with --vae Wan2.2_VAE.safetensors to feed camera images)");
  return *encoder_;
}

const Plan& EngineModel::teacher_prologue() const {
  if (!teacher_prologue_) fail(bundle_.path().string(), ": has no teacher (convert the export with --keep-lora)");
  return *teacher_prologue_;
}

const Plan& EngineModel::teacher_step() const {
  if (!teacher_step_) fail(bundle_.path().string(), ": has no teacher (convert the export with --keep-lora)");
  return *teacher_step_;
}

std::optional<size_t> EngineModel::find_interval(double t, double r) const {
  const auto& intervals = bundle_.intervals();
  for (size_t i = 0; i < intervals.size(); ++i)
    if (intervals[i].t == t && intervals[i].r == r) return i;
  return std::nullopt;
}

size_t EngineModel::interval_index(double t, double r) const {
  if (auto i = find_interval(t, r)) return *i;
  fail(bundle_.path().string(), ": no step compiled for the interval (", t, ", ", r, ")");
}

EngineSession::EngineSession(std::shared_ptr<const EngineModel> model) : model_(std::move(model)), pool_(model_->threads()) {
  size_t arena = 0, scratch = model_->has_scheduler() ? model_->scheduler().scratch_floats_per_thread() : 0;
  for (size_t i = 0; i < model_->step_count(); ++i) {
    arena = std::max(arena, model_->step(i).arena_bytes());
    scratch = std::max(scratch, model_->step(i).scratch_floats_per_thread());
  }
  scratch = std::max(scratch, model_->prologue().scratch_floats_per_thread());
  if (model_->has_instruction()) {
    const Plan& instruction = model_->instruction();
    scratch = std::max(scratch, instruction.scratch_floats_per_thread());
    // Its own arena, which only it writes: its outputs outlive the call. Its scratch is the prologue's.
    instruction_.reserve(instruction.arena_bytes(), 0);
    size_t key = 0;
    for (const auto& [name, slot] : instruction.inputs()) key += slot.bytes();
    instruction_key_.resize(key);
    for (const std::string& name : model_->prologue().external_inputs())
      prologue_externals_.push_back(instruction_.data() + instruction.output(name).offset);
  }
  if (model_->has_encoder()) {
    const Plan& encoder = model_->encoder();
    scratch = std::max(scratch, encoder.scratch_floats_per_thread());
    encoder_.reserve(encoder.arena_bytes(), 0);  // its scratch is the prologue's
    obs_latent_.resize(size_t(numel(encoder.output("obs_latent").shape)));
    canvas_.resize(size_t(numel(encoder.input("pixels").shape)));  // [3, 1, H, W] floats: H x W x 3 bytes
  }
  context_.reserve(model_->prologue().arena_bytes(), scratch * size_t(pool_.threads()));
  work_.reserve(arena, scratch * size_t(pool_.threads()));
  if (model_->has_scheduler()) scheduler_.reserve(model_->scheduler().arena_bytes(), scratch * size_t(pool_.threads()));
  // Every step plan has the same structure, so one table of external addresses serves them all.
  const Plan& step = model_->step(0);
  for (const std::string& name : step.external_inputs())
    externals_.push_back(context_.data() + model_->prologue().output(name).offset);
  context_mask_.resize(size_t(model_->config().context_tokens()));
  runner_ = std::make_unique<PolicyRunner>(*this);
}

EngineSession::~EngineSession() = default;

void EngineSession::run(const Inputs& inputs, Outputs& outputs, const RunOptions& options) {
  profiler_ = options.profiler;
  // Indexed by Policy::Kind, the model's default resolved; names must outlive the profiler.
  static constexpr const char* kCallName[] = {"default", "adaptive", "fixed", "gate"};
  ProfileScope call(profiler_, ProfileKind::call, kCallName[int(runner_->resolve(options.policy).kind)]);
  try {
    outputs.canvas_ms = outputs.encoder_ms = 0;
    if (inputs.images.empty()) {
      runner_->run(inputs, outputs, options);
    } else {
      // The images' latent first, then the call on it: the same call as with that latent given.
      model_->encoder();  // names --vae for a bundle without one
      check_call(config(), inputs, outputs, options);
      image_views_.clear();
      for (const CameraImage& image : inputs.images) image_views_.push_back({image.rgb, image.height, image.width, image.row_stride});
      encode(image_views_, outputs.canvas.empty() ? canvas_.data() : outputs.canvas.data(), obs_latent_.data(), &outputs.canvas_ms,
             &outputs.encoder_ms);
      if (!outputs.obs_latent.empty()) std::copy(obs_latent_.begin(), obs_latent_.end(), outputs.obs_latent.begin());
      Inputs with_latent = inputs;
      with_latent.images = {};
      with_latent.obs_latent = obs_latent_;
      runner_->run(with_latent, outputs, options);  // sets call_ms, leaves canvas_ms and encoder_ms
      outputs.call_ms += outputs.canvas_ms + outputs.encoder_ms;
    }
  } catch (...) {
    profiler_ = nullptr;
    throw;
  }
  profiler_ = nullptr;
}

void EngineSession::encode(std::span<const RgbView> images, uint8_t* canvas, float* obs_latent, double* canvas_ms, double* encoder_ms) {
  const Plan& p = model_->encoder();
  const CanvasConfig& layout = *config().canvas;  // a bundle with an encoder has a canvas (Bundle::open checks)
  auto ms_since = [](std::chrono::steady_clock::time_point t) {
    return std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t).count();
  };
  auto start = std::chrono::steady_clock::now();
  {
    ProfileScope step(profiler_, ProfileKind::step, "canvas", "canvas");
    const RgbImage image = with_context("images", [&] { return build_canvas(layout, images); });
    std::copy(image.pixels.begin(), image.pixels.end(), canvas);
    canvas_pixels(image.view(), reinterpret_cast<float*>(encoder_.data() + p.input("pixels").offset));
  }
  if (canvas_ms) *canvas_ms = ms_since(start);
  start = std::chrono::steady_clock::now();
  {
    ProfileScope step(profiler_, ProfileKind::step, "encoder", p.name().c_str());
    p.run(encoder_.data(), context_.scratch(), pool_, nullptr, profiler_);
  }
  const Plan::Slot& out = p.output("obs_latent");
  std::memcpy(obs_latent, encoder_.data() + out.offset, out.bytes());
  if (encoder_ms) *encoder_ms = ms_since(start);
}

// The call's bytes of the builder's prologue input `name` (context_mask_ filled for this call).
const void* EngineSession::prologue_input(const std::string& name, const Inputs& in, const float* state_normalized) const {
  if (name == "text") return in.text.data();
  if (name == "obs_latent") return in.obs_latent.data();
  if (name == "state") return state_normalized;
  if (name == "context_mask") return context_mask_.data();
  fail("plan ", model_->prologue().name(), ": input '", name, "' is not one a call provides");
}

// Call after filling context_mask_ for this call.
void EngineSession::write_prologue_inputs(const Plan& p, std::byte* arena, const Inputs& in, const float* state_normalized) {
  for (const auto& [name, slot] : p.inputs()) std::memcpy(arena + slot.offset, prologue_input(name, in, state_normalized), slot.bytes());
}

// Runs the instruction's plan unless its inputs equal, byte for byte, those of its last run in this session
// (and reuse is allowed): then its arena still holds exactly the outputs this call would compute. Returns
// whether it was kept.
bool EngineSession::run_instruction(const Inputs& in, const float* state_normalized, bool reuse) {
  const Plan& p = model_->instruction();
  bool same = instruction_valid_ && reuse;
  size_t at = 0;
  for (const auto& [name, slot] : p.inputs()) {
    same = same && std::memcmp(instruction_key_.data() + at, prologue_input(name, in, state_normalized), slot.bytes()) == 0;
    at += slot.bytes();
  }
  if (same) return true;
  instruction_valid_ = false;  // until the run below completes (a throwing kernel leaves no stale key)
  at = 0;
  for (const auto& [name, slot] : p.inputs()) {
    const void* bytes = prologue_input(name, in, state_normalized);
    std::memcpy(instruction_key_.data() + at, bytes, slot.bytes());
    std::memcpy(instruction_.data() + slot.offset, bytes, slot.bytes());
    at += slot.bytes();
  }
  ProfileScope step(profiler_, ProfileKind::step, "instruction", p.name().c_str());
  p.run(instruction_.data(), context_.scratch(), pool_, nullptr, profiler_);
  instruction_valid_ = true;
  return false;
}

Denoiser::InstructionUse EngineSession::prologue(const Inputs& in, const float* state_normalized, bool reuse_instruction) {
  InstructionUse use;
  const Plan& p = model_->prologue();
  // The steps read the mask too, but the prologue's planner may reuse its input slot: keep a copy.
  fill_context_mask(in, model_->config().text_len, true, context_mask_.data());
  if (model_->has_instruction()) {
    const auto start = std::chrono::steady_clock::now();
    use.reused = run_instruction(in, state_normalized, reuse_instruction);
    if (!use.reused) use.ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - start).count();
  }
  write_prologue_inputs(p, context_.data(), in, state_normalized);
  ProfileScope step(profiler_, ProfileKind::step, "prologue", p.name().c_str());
  p.run(context_.data(), context_.scratch(), pool_, prologue_externals_.empty() ? nullptr : prologue_externals_.data(), profiler_);
  return use;
}

void EngineSession::velocity(const float* x, double t, double r, float* u, float* hidden) {
  const size_t interval = model_->interval_index(t, r);
  const Plan& s = model_->step(interval);
  std::byte* arena = work_.data();
  std::memcpy(arena + s.input("x").offset, x, s.input("x").bytes());
  std::memcpy(arena + s.input("context_mask").offset, context_mask_.data(), context_mask_.size());
  ProfileScope step(profiler_, ProfileKind::step, model_->bundle().intervals()[interval].label.c_str(), s.name().c_str());
  s.run(arena, work_.scratch(), pool_, externals_.data(), profiler_);
  const Plan::Slot& velocity = s.output("velocity");
  std::memcpy(u, arena + velocity.offset, velocity.bytes());
  if (hidden) {
    const Plan::Slot& h = s.output("hidden");
    std::memcpy(hidden, arena + h.offset, h.bytes());
  }
}

void EngineSession::scheduler(const float* hidden, const float* velocity, const float* state_normalized, const Inputs& in,
                              float* risk, float* benefit) {
  const Plan& p = model_->scheduler();
  std::byte* arena = scheduler_.data();
  auto put = [&](const char* name, const void* data) { std::memcpy(arena + p.input(name).offset, data, p.input(name).bytes()); };
  put("action_hidden", hidden);
  put("action_velocity", velocity);
  put("state", state_normalized);
  put("text", in.text.data());
  fill_context_mask(in, config().text_len, false, reinterpret_cast<uint8_t*>(arena + p.input("text_mask").offset));
  ProfileScope step(profiler_, ProfileKind::step, "scheduler", p.name().c_str());
  p.run(arena, scheduler_.scratch(), pool_, nullptr, profiler_);
  std::memcpy(risk, arena + p.output("risk").offset, p.output("risk").bytes());
  std::memcpy(benefit, arena + p.output("benefit").offset, p.output("benefit").bytes());
}

Denoiser::InstructionUse EngineSession::run_prologue(const CallInputs& in, bool reuse_instruction) {
  const std::vector<float> state = normalize_state(in.state.to_f32(), stats().state_mean, stats().state_std);
  return prologue(input_views(in), state.data(), reuse_instruction);
}

std::vector<float> EngineSession::velocity(const std::vector<float>& x, double t, double r, std::vector<float>* hidden) {
  const ModelConfig& c = config();
  std::vector<float> u(size_t(c.action.horizon * c.action.action_dim));
  if (hidden) hidden->resize(size_t(c.action.horizon * c.action.hidden_dim));
  velocity(x.data(), t, r, u.data(), hidden ? hidden->data() : nullptr);
  return u;
}

void EngineSession::run_teacher_prologue(const CallInputs& in) {
  const Plan& p = model_->teacher_prologue();
  teacher_context_.reserve(p.arena_bytes(), std::max(p.scratch_floats_per_thread(), model_->teacher_step().scratch_floats_per_thread()) * size_t(pool_.threads()));
  const std::vector<float> state = normalize_state(in.state.to_f32(), stats().state_mean, stats().state_std);
  const Inputs views = input_views(in);
  fill_context_mask(views, model_->config().text_len, true, context_mask_.data());
  write_prologue_inputs(p, teacher_context_.data(), views, state.data());
  p.run(teacher_context_.data(), teacher_context_.scratch(), pool_);
}

std::vector<float> EngineSession::teacher_velocity(const std::vector<float>& x, double t) {
  const Plan& s = model_->teacher_step();
  const Plan& p = model_->teacher_prologue();
  work_.reserve(s.arena_bytes(), s.scratch_floats_per_thread() * size_t(pool_.threads()));
  std::vector<const void*> externals;
  for (const std::string& name : s.external_inputs()) externals.push_back(teacher_context_.data() + p.output(name).offset);
  std::byte* arena = work_.data();
  const float tr[1] = {float(t)};
  std::memcpy(arena + s.input("x").offset, x.data(), s.input("x").bytes());
  std::memcpy(arena + s.input("t").offset, tr, sizeof tr);
  if (s.inputs().count("r")) std::memcpy(arena + s.input("r").offset, tr, sizeof tr);  // the teacher ignores r
  std::memcpy(arena + s.input("context_mask").offset, context_mask_.data(), context_mask_.size());
  s.run(arena, work_.scratch(), pool_, externals.data());
  const float* u = reinterpret_cast<const float*>(arena + s.output("velocity").offset);
  return std::vector<float>(u, u + numel(s.output("velocity").shape));
}

}  // namespace wam
