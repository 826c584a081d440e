#include "runtime/engine_runner.h"

#include <algorithm>
#include <chrono>
#include <cstring>

#include "base/error.h"

namespace wam {

std::shared_ptr<const EngineModel> EngineModel::load(const std::filesystem::path& path, const EngineOptions& options) {
  if (options.threads < 1) fail("--threads: expected a positive number, got ", options.threads);
  auto model = std::shared_ptr<EngineModel>(new EngineModel(Bundle::open(path)));
  model->isa_ = kernels::choose_isa(options.isa);
  model->threads_ = options.threads;
  const Bundle& b = model->bundle_;
  model->weights_ = std::make_unique<WeightStorePacked>(b.plain_weights(), b.gemm_dtype(), &b.packed_weights());
  PlanOptions po{b.gemm_dtype(), model->isa_, options.threads, {}};
  model->prologue_ = Plan::build(b.prologue(), *model->weights_, po);
  model->scheduler_ = Plan::build(b.scheduler(), *model->weights_, po);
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

const Plan& EngineModel::teacher_prologue() const {
  if (!teacher_prologue_) fail(bundle_.path().string(), ": has no teacher (convert the export with --keep-lora)");
  return *teacher_prologue_;
}

const Plan& EngineModel::teacher_step() const {
  if (!teacher_step_) fail(bundle_.path().string(), ": has no teacher (convert the export with --keep-lora)");
  return *teacher_step_;
}

size_t EngineModel::interval_index(double t, double r) const {
  const auto& intervals = bundle_.intervals();
  for (size_t i = 0; i < intervals.size(); ++i)
    if (intervals[i].t == t && intervals[i].r == r) return i;
  fail(bundle_.path().string(), ": no step compiled for the interval (", t, ", ", r, ")");
}

EngineSession::EngineSession(std::shared_ptr<const EngineModel> model) : model_(std::move(model)), pool_(model_->threads()) {
  size_t arena = 0, scratch = model_->scheduler().scratch_floats_per_thread();
  for (size_t i = 0; i < model_->step_count(); ++i) {
    arena = std::max(arena, model_->step(i).arena_bytes());
    scratch = std::max(scratch, model_->step(i).scratch_floats_per_thread());
  }
  arena = std::max(arena, model_->scheduler().arena_bytes());
  scratch = std::max(scratch, model_->prologue().scratch_floats_per_thread());
  context_.reserve(model_->prologue().arena_bytes(), scratch * size_t(pool_.threads()));
  work_.reserve(arena, scratch * size_t(pool_.threads()));
  // Every step plan has the same structure, so one table of external addresses serves them all.
  const Plan& step = model_->step(0);
  for (const std::string& name : step.external_inputs())
    externals_.push_back(context_.data() + model_->prologue().output(name).offset);
}

void EngineSession::write_prologue_inputs(const Plan& p, std::byte* arena, const CallInputs& in) const {
  const ModelConfig& c = model_->config();
  auto put = [&](const std::string& name, const void* data) { std::memcpy(arena + p.input(name).offset, data, p.input(name).bytes()); };
  put("text", in.text.data());
  put("obs_latent", in.obs_latent.data());
  const std::vector<float> state = normalize_state(in.state.to_f32(), model_->bundle().stats().state_mean, model_->bundle().stats().state_std);
  put("state", state.data());
  uint8_t* mask = reinterpret_cast<uint8_t*>(arena + p.input("context_mask").offset);
  std::memcpy(mask, in.text_mask.data(), size_t(c.text_len));
  mask[c.text_len] = 1;  // the proprio token
}

void EngineSession::run_prologue(const CallInputs& in) {
  const Plan& p = model_->prologue();
  write_prologue_inputs(p, context_.data(), in);
  p.run(context_.data(), context_.scratch(), pool_);
}

void EngineSession::run_teacher_prologue(const CallInputs& in) {
  const Plan& p = model_->teacher_prologue();
  teacher_context_.reserve(p.arena_bytes(), std::max(p.scratch_floats_per_thread(), model_->teacher_step().scratch_floats_per_thread()) * size_t(pool_.threads()));
  write_prologue_inputs(p, teacher_context_.data(), in);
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
  std::memcpy(arena + s.input("context_mask").offset, teacher_context_.data() + p.input("context_mask").offset,
              s.input("context_mask").bytes());
  s.run(arena, work_.scratch(), pool_, externals.data());
  const float* u = reinterpret_cast<const float*>(arena + s.output("velocity").offset);
  return std::vector<float>(u, u + numel(s.output("velocity").shape));
}

std::vector<float> EngineSession::velocity(const std::vector<float>& x, double t, double r, std::vector<float>* hidden) {
  const Plan& s = model_->step(model_->interval_index(t, r));
  std::byte* arena = work_.data();
  std::memcpy(arena + s.input("x").offset, x.data(), s.input("x").bytes());
  std::memcpy(arena + s.input("context_mask").offset, context_.data() + model_->prologue().input("context_mask").offset,
              s.input("context_mask").bytes());
  s.run(arena, work_.scratch(), pool_, externals_.data());
  const float* u = reinterpret_cast<const float*>(arena + s.output("velocity").offset);
  if (hidden) {
    const float* h = reinterpret_cast<const float*>(arena + s.output("hidden").offset);
    hidden->assign(h, h + numel(s.output("hidden").shape));
  }
  return std::vector<float>(u, u + numel(s.output("velocity").shape));
}

CallResult EngineSession::run_fixed(const CallInputs& in, int budget, CallTimings* timings) {
  const ModelConfig& c = model_->config();
  const auto& budgets = model_->bundle().manifest().at("budgets");
  if (std::find(budgets.begin(), budgets.end(), budget) == budgets.end())
    fail("budget ", budget, " was not compiled into ", model_->bundle().path().string(), " (budgets ", budgets.dump(), ")");
  using Clock = std::chrono::steady_clock;
  auto ms = [](Clock::time_point start) { return std::chrono::duration<double, std::milli>(Clock::now() - start).count(); };
  if (timings) timings->step_ms.clear();
  auto start = Clock::now();
  run_prologue(in);
  if (timings) timings->prologue_ms = ms(start);
  const Rollout rollout = run_fixed_budget(
      [&](const std::vector<float>& x, double t, double r) {
        const auto step_start = Clock::now();
        std::vector<float> u = velocity(x, t, r);
        if (timings) timings->step_ms.push_back(ms(step_start));
        return u;
      },
      in.noise.to_f32(), budget, c.shift);
  return call_result(rollout, budget, c, model_->bundle().stats());
}

}  // namespace wam
