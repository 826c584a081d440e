// The embedding API (wam/wam.hpp) over the engine's model and session.
#include "wam/wam.hpp"

#include "base/error.h"
#include "runtime/engine_runner.h"
#include "runtime/policy.h"

namespace wam {

std::shared_ptr<const Model> Model::load(const std::string& path, const ModelOptions& options) {
  EngineOptions o;
  if (!options.isa.empty()) {
    o.isa = kernels::isa_from_name(options.isa);
    if (!o.isa) fail("isa: unknown ISA '", options.isa, "' (expected portable, avx2, avx512, avx512bf16 or amx)");
  }
  if (options.threads < 0) fail("threads: expected 0 (the machine's cores) or a positive number, got ", options.threads);
  if (options.threads > 0) o.threads = options.threads;
  o.lock_weights = options.lock_weights;
  return std::make_shared<const Model>(EngineModel::load(path, o));
}

Model::Model(std::shared_ptr<const EngineModel> engine) : engine_(std::move(engine)) {
  const ModelConfig& c = engine_->config();
  info_.horizon = c.action.horizon;
  info_.action_dim = c.action.action_dim;
  info_.text_len = c.text_len;
  info_.text_dim = c.action.text_dim;
  info_.proprio_dim = c.proprio_dim;
  info_.latent_channels = c.video.in_dim;
  info_.latent_h = c.latent_h;
  info_.latent_w = c.latent_w;
  info_.has_encoder = engine_->has_encoder();
  if (c.canvas) {
    info_.canvas_height = c.canvas->height, info_.canvas_width = c.canvas->width;
    for (const CanvasCamera& k : c.canvas->cameras) info_.cameras.push_back(k.name);
  }
  info_.budgets = c.budgets;
  for (int k : engine_->bundle().manifest().at("budgets")) info_.compiled_budgets.push_back(k);
  info_.modalities = c.scheduler.modalities;
  info_.has_gate = engine_->bundle().stats().gate.has_value();
  info_.has_scheduler = c.has_scheduler;
  info_.teacher_only = c.teacher_only();
  info_.default_policy = default_policy(c, info_.compiled_budgets).name();
  info_.isa = kernels::isa_name(engine_->isa());
  info_.threads = engine_->threads();
}

Model::~Model() = default;

Session::Session(std::shared_ptr<const Model> model) : model_(std::move(model)) {
  if (!model_) fail("Session: no model");
  // The session shares the engine model; the Model handle stays alive with it.
  session_ = std::make_unique<EngineSession>(std::shared_ptr<const EngineModel>(model_, &model_->engine()));
}

Session::~Session() = default;
Session::Session(Session&&) noexcept = default;
Session& Session::operator=(Session&&) noexcept = default;

void Session::run(const Inputs& inputs, Outputs& outputs, const RunOptions& options) {
  if (!session_) fail("Session: used after it was moved from");
  session_->run(inputs, outputs, options);
}

}  // namespace wam
