#include "runtime/reference_runner.h"

#include "engine/reference_executor.h"

namespace wam {

CallResult call_result(const Rollout& rollout, int budget, const ModelConfig& c, const NormStats& stats) {
  const Shape shape{c.action.horizon, c.action.action_dim};
  CallResult result;
  result.action_normalized = Tensor::from_f32(shape, rollout.action_normalized);
  result.preview = Tensor::from_f32(shape, rollout.preview);
  result.action = Tensor::from_f32(shape, denormalize_action(rollout.action_normalized, stats.action_mean, stats.action_std, c.action.action_dim));
  result.budget = budget;
  result.evaluations = rollout.evaluations;
  return result;
}

ReferenceRunner::ReferenceRunner(const Export& model, bool teacher)
    : model_(model), graphs_(teacher ? model.teacher_graphs() : model.student_graphs()) {}

TensorMap ReferenceRunner::prologue(const CallInputs& in) const {
  const ModelConfig& c = model_.config;
  Tensor mask = Tensor::zeros(DType::U8, {c.context_tokens()});
  uint8_t* m = mask.mutable_data_as<uint8_t>();
  for (int64_t i = 0; i < c.text_len; ++i) m[i] = in.text_mask.data_as<uint8_t>()[i];
  m[c.text_len] = 1;  // the proprio token is always attended
  const Tensor state = Tensor::from_f32({c.proprio_dim}, normalize_state(in.state.to_f32(), model_.stats.state_mean, model_.stats.state_std));
  TensorMap out = run_reference(graphs_.prologue, model_.weights,
                                {{"text", in.text}, {"context_mask", mask}, {"state", state}, {"obs_latent", in.obs_latent}});
  out["context_mask"] = mask;
  return out;
}

std::vector<float> ReferenceRunner::velocity(const TensorMap& prologue, const std::vector<float>& x, double t, double r,
                                             std::vector<float>* hidden) const {
  const ModelConfig& c = model_.config;
  TensorMap inputs;
  for (ValueId id : graphs_.step.inputs()) {
    const std::string& name = graphs_.step.value(id).name;
    if (auto it = prologue.find(name); it != prologue.end()) inputs[name] = it->second;
  }
  inputs["x"] = Tensor::from_f32({c.action.horizon, c.action.action_dim}, x);
  inputs["t"] = Tensor::from_f32({1}, {float(t)});
  inputs["r"] = Tensor::from_f32({1}, {float(r)});
  TensorMap out = run_reference(graphs_.step, model_.weights, inputs);
  if (hidden) *hidden = out.at("hidden").to_f32();
  return out.at("velocity").to_f32();
}

CallResult ReferenceRunner::run_fixed(const CallInputs& in, int budget) const {
  const ModelConfig& c = model_.config;
  const TensorMap context = prologue(in);
  const Rollout rollout = run_fixed_budget(
      [&](const std::vector<float>& x, double t, double r) { return velocity(context, x, t, r); },
      in.noise.to_f32(), budget, c.shift);
  return call_result(rollout, budget, c, model_.stats);
}

}  // namespace wam
