#include "runtime/call_io.h"

#include <algorithm>
#include <cmath>

#include "base/error.h"
#include "base/random.h"

namespace wam {
namespace {

Tensor take(const TensorMap& given, const std::string& name, const Shape& shape, bool allow_u8) {
  const Tensor& t = given.at(name);
  if (t.dtype() != DType::F32 && !(allow_u8 && t.dtype() == DType::U8))
    fail("input '", name, "': expected dtype F32", allow_u8 ? " or U8" : "", ", got ", dtype_name(t.dtype()));
  if (t.shape() != shape) fail("input '", name, "': expected shape ", shape_str(shape), ", got ", shape_str(t.shape()));
  return t;
}

}  // namespace

CallInputs complete_inputs(const ModelConfig& c, const TensorMap& given, uint64_t seed, TensorMap& generated) {
  const std::vector<std::string> known = {"noise", "text", "text_mask", "state", "obs_latent"};
  for (const auto& [name, t] : given)
    if (std::find(known.begin(), known.end(), name) == known.end())
      fail("input '", name, "': not an input of this model (expected noise, text, text_mask, state, obs_latent)");

  auto get = [&](const std::string& name, const Shape& shape) {
    if (given.count(name)) return take(given, name, shape, false);
    Tensor t = Tensor::from_f32(shape, normal_stream(seed, "input." + name, numel(shape)));
    generated[name] = t;
    return t;
  };
  CallInputs in;
  in.noise = get("noise", {c.action.horizon, c.action.action_dim});
  in.text = get("text", {c.text_len, c.action.text_dim});
  in.state = get("state", {c.proprio_dim});
  in.obs_latent = get("obs_latent", {c.video.in_dim, 1, c.latent_h, c.latent_w});
  in.text_mask = Tensor::zeros(DType::U8, {c.text_len});
  uint8_t* mask = in.text_mask.mutable_data_as<uint8_t>();
  if (given.count("text_mask")) {
    const Tensor m = take(given, "text_mask", {c.text_len}, true);
    for (int64_t i = 0; i < c.text_len; ++i)
      mask[i] = m.dtype() == DType::U8 ? uint8_t(m.data_as<uint8_t>()[i] != 0) : uint8_t(m.data_as<float>()[i] != 0.0f);
  } else {
    std::fill(mask, mask + c.text_len, uint8_t(1));  // upstream FastWAM attends to every text token
  }
  return in;
}

std::vector<float> normalize_state(const std::vector<float>& state, const std::vector<double>& mean, const std::vector<double>& std) {
  std::vector<float> out(state.size());
  for (size_t i = 0; i < state.size(); ++i)
    out[i] = float(std::clamp((double(state[i]) - mean[i]) / (std[i] + 1e-8), -5.0, 5.0));
  return out;
}

std::vector<float> denormalize_action(const std::vector<float>& action, const std::vector<double>& mean, const std::vector<double>& std,
                                      int64_t action_dim) {
  std::vector<float> out(action.size());
  for (size_t i = 0; i < action.size(); ++i) {
    const size_t d = i % size_t(action_dim);
    out[i] = float(double(action[i]) * (std[d] + 1e-8) + mean[d]);
  }
  return out;
}

}  // namespace wam
