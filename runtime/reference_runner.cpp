#include "runtime/reference_runner.h"

#include <algorithm>

#include "engine/reference_executor.h"

namespace wam {
namespace {

Tensor mask_tensor(const Inputs& in, int64_t text_len, bool with_proprio) {
  Tensor mask = Tensor::zeros(DType::U8, {text_len + (with_proprio ? 1 : 0)});
  fill_context_mask(in, text_len, with_proprio, mask.mutable_data_as<uint8_t>());
  return mask;
}

Tensor f32(const Shape& shape, const float* data) { return Tensor::from_f32(shape, std::vector<float>(data, data + numel(shape))); }

}  // namespace

ReferenceRunner::ReferenceRunner(const Export& model, bool teacher)
    : model_(model), graphs_(teacher ? model.teacher_graphs() : model.student_graphs()), runner_(std::make_unique<PolicyRunner>(*this)) {}

ReferenceRunner::~ReferenceRunner() = default;

void ReferenceRunner::run(const Inputs& inputs, Outputs& outputs, const RunOptions& options) { runner_->run(inputs, outputs, options); }

TensorMap ReferenceRunner::prologue_tensors(const Inputs& in, const float* state_normalized) const {
  const ModelConfig& c = model_.config;
  const Tensor mask = mask_tensor(in, c.text_len, true);
  TensorMap out = run_reference(graphs_.prologue, model_.weights,
                                {{"text", f32({c.text_len, c.action.text_dim}, in.text.data())},
                                 {"context_mask", mask},
                                 {"state", f32({c.proprio_dim}, state_normalized)},
                                 {"obs_latent", f32({c.video.in_dim, 1, c.latent_h, c.latent_w}, in.obs_latent.data())}});
  out["context_mask"] = mask;
  return out;
}

TensorMap ReferenceRunner::prologue(const CallInputs& in) const {
  const std::vector<float> state = normalize_state(in.state.to_f32(), model_.stats.state_mean, model_.stats.state_std);
  return prologue_tensors(input_views(in), state.data());
}

Denoiser::InstructionUse ReferenceRunner::prologue(const Inputs& in, const float* state_normalized, bool) {
  context_ = prologue_tensors(in, state_normalized);
  return {};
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

void ReferenceRunner::velocity(const float* x, double t, double r, float* u, float* hidden) {
  const ModelConfig& c = model_.config;
  std::vector<float> h;
  const std::vector<float> v = velocity(context_, std::vector<float>(x, x + c.action.horizon * c.action.action_dim), t, r, hidden ? &h : nullptr);
  std::copy(v.begin(), v.end(), u);
  if (hidden) std::copy(h.begin(), h.end(), hidden);
}

void ReferenceRunner::scheduler(const float* hidden, const float* velocity, const float* state_normalized, const Inputs& in,
                                float* risk, float* benefit) {
  const ModelConfig& c = model_.config;
  const TensorMap out = run_reference(graphs_.scheduler, model_.scheduler_weights,
                                      {{"action_hidden", f32({c.action.horizon, c.action.hidden_dim}, hidden)},
                                       {"action_velocity", f32({c.action.horizon, c.action.action_dim}, velocity)},
                                       {"state", f32({c.proprio_dim}, state_normalized)},
                                       {"text", f32({c.text_len, c.action.text_dim}, in.text.data())},
                                       {"text_mask", mask_tensor(in, c.text_len, false)}});
  const std::vector<float> r = out.at("risk").to_f32(), b = out.at("benefit").to_f32();
  std::copy(r.begin(), r.end(), risk);
  std::copy(b.begin(), b.end(), benefit);
}

}  // namespace wam
