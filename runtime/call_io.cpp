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

CallInputs complete_inputs(const ModelConfig& c, const TensorMap& given, uint64_t seed, TensorMap& generated, bool need_frames) {
  const std::vector<std::string> known = {"noise", "text", "text_mask", "state", "obs_latent", "frames"};
  for (const auto& [name, t] : given)
    if (std::find(known.begin(), known.end(), name) == known.end())
      fail("input '", name, "': not an input of this model (expected noise, text, text_mask, state, obs_latent, frames)");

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
  if (auto it = given.find("frames"); it != given.end()) {
    const Tensor& f = it->second;
    if (f.dtype() != DType::U8) fail("input 'frames': expected dtype U8, got ", dtype_name(f.dtype()));
    if (f.shape().size() != 4 || f.shape()[0] != 3 || f.shape()[3] != 3 || f.shape()[1] < 1 || f.shape()[2] < 1)
      fail("input 'frames': expected shape [3, H, W, 3] (the last three RGB frames), got ", shape_str(f.shape()));
    in.frames = f;
  } else if (need_frames) {
    // Three frames of a scene that drifts: each pixel a smooth ramp plus keyed noise, shifted per frame.
    const Shape shape{3, 48, 64, 3};
    const std::vector<float> noise = normal_stream(seed, "input.frames", numel(shape));
    in.frames = Tensor::zeros(DType::U8, shape);
    uint8_t* px = in.frames.mutable_data_as<uint8_t>();
    for (int64_t i = 0; i < numel(shape); ++i) {
      const int64_t frame = i / (48 * 64 * 3), x = (i / 3) % 64;
      px[i] = uint8_t(std::clamp(96.0 + 2.0 * double(x + 3 * frame) + 24.0 * double(noise[size_t(i)]), 0.0, 255.0));
    }
    generated["frames"] = in.frames;
  }
  return in;
}

CallOutputs::CallOutputs(const ModelConfig& c) {
  const Shape chunk{c.action.horizon, c.action.action_dim};
  const int64_t modalities = int64_t(c.scheduler.modalities.size());
  action = Tensor::zeros(DType::F32, chunk);
  action_normalized = Tensor::zeros(DType::F32, chunk);
  preview = Tensor::zeros(DType::F32, chunk);
  risk = Tensor::zeros(DType::F32, {modalities});
  benefit = Tensor::zeros(DType::F32, {int64_t(c.budgets.size()), modalities});
  auto span = [](Tensor& t) { return std::span<float>(t.mutable_data_as<float>(), size_t(t.numel())); };
  view.action = span(action);
  view.action_normalized = span(action_normalized);
  view.preview = span(preview);
  view.risk = span(risk);
  view.benefit = span(benefit);
}

std::vector<std::pair<std::string, Tensor>> CallOutputs::tensors() const {
  auto i32 = [](int value) {
    Tensor t = Tensor::zeros(DType::I32, {1});
    t.mutable_data_as<int32_t>()[0] = value;
    return t;
  };
  std::vector<std::pair<std::string, Tensor>> out = {{"action", action}, {"action_normalized", action_normalized}, {"preview", preview}};
  if (risk.numel() > 0) out.insert(out.end(), {{"risk", risk}, {"benefit", benefit}});  // a model without a scheduler has none
  out.insert(out.end(), {{"budget", i32(view.budget)}, {"evaluations", i32(view.evaluations)}});
  return out;
}

bool is_run_output(const std::string& name) {
  static const std::vector<std::string> outputs = {"action", "action_normalized", "preview", "risk", "benefit", "budget", "evaluations", "canvas"};
  return std::find(outputs.begin(), outputs.end(), name) != outputs.end();
}

Inputs input_views(const CallInputs& in) {
  Inputs v;
  v.noise = {in.noise.data_as<float>(), size_t(in.noise.numel())};
  v.text = {in.text.data_as<float>(), size_t(in.text.numel())};
  v.text_mask = {in.text_mask.data_as<uint8_t>(), size_t(in.text_mask.numel())};
  v.state = {in.state.data_as<float>(), size_t(in.state.numel())};
  v.obs_latent = {in.obs_latent.data_as<float>(), size_t(in.obs_latent.numel())};
  if (!in.frames.shape().empty()) {  // a default Tensor is a scalar shape, not a frame stack
    v.frames = {in.frames.data_as<uint8_t>(), size_t(in.frames.numel())};
    v.frame_height = in.frames.shape()[1];
    v.frame_width = in.frames.shape()[2];
  }
  return v;
}

namespace {

void check_size(const char* name, size_t got, int64_t expected, const char* what) {
  if (got != size_t(expected)) fail(name, ": expected ", expected, " ", what, " (", "docs/run-io.md), got ", got);
}

void check_values(const char* name, std::span<const float> v) {
  for (size_t i = 0; i < v.size(); ++i) {
    if (!std::isfinite(v[i])) fail(name, ": non-finite value ", v[i], " at index ", i, " (--allow-nonfinite passes it through)");
    if (std::fabs(v[i]) > kInputLimit)
      fail(name, ": value ", v[i], " at index ", i, " is beyond +-", kInputLimit, " (--allow-nonfinite passes it through)");
  }
}

}  // namespace

void check_finite(const char* name, const float* data, size_t count) {
  for (size_t i = 0; i < count; ++i)
    if (!std::isfinite(data[i])) fail(name, ": non-finite value ", data[i], " at index ", i, " after the call (--allow-nonfinite returns it)");
}

void check_call(const ModelConfig& c, const Inputs& in, const Outputs& out, const RunOptions& options) {
  const int64_t chunk = c.action.horizon * c.action.action_dim;
  check_size("noise", in.noise.size(), chunk, "floats [horizon, action_dim]");
  check_size("text", in.text.size(), c.text_len * c.action.text_dim, "floats [text_len, text_dim]");
  if (!in.text_mask.empty()) check_size("text_mask", in.text_mask.size(), c.text_len, "bytes [text_len]");
  check_size("state", in.state.size(), c.proprio_dim, "floats [proprio_dim]");
  const int64_t latent = c.video.in_dim * c.latent_h * c.latent_w;
  if (in.images.empty()) {
    check_size("obs_latent", in.obs_latent.size(), latent, "floats [in_dim, 1, latent_h, latent_w]");
  } else {
    // Camera images instead of the latent (a model with an encoder; the session checks that it has one).
    if (!in.obs_latent.empty()) fail("obs_latent: given as well as camera images (give one or the other)");
    for (size_t i = 0; i < in.images.size(); ++i) {
      const CameraImage& m = in.images[i];
      if (!m.rgb || m.height < 1 || m.width < 1 || m.row_stride < 3 * m.width)
        fail("images[", i, "]: ", m.rgb ? "" : "NULL pixels, ", m.height, " x ", m.width, " with rows ", m.row_stride,
             " bytes apart (expected a positive size and rows of at least 3 x width bytes)");
    }
  }
  if (!out.canvas.empty()) {
    if (!c.canvas) fail("canvas: this model has no observation.canvas");
    check_size("canvas", out.canvas.size(), c.canvas->height * c.canvas->width * 3, "bytes [canvas height, width, 3]");
  }
  if (!out.obs_latent.empty()) check_size("obs_latent (output)", out.obs_latent.size(), latent, "floats [in_dim, 1, latent_h, latent_w]");
  if (!in.frames.empty() || in.frame_height || in.frame_width) {
    if (in.frame_height < 1 || in.frame_width < 1) fail("frames: frame_height and frame_width must be positive, got ", in.frame_height, " x ", in.frame_width);
    check_size("frames", in.frames.size(), 3 * in.frame_height * in.frame_width * 3, "bytes [3, frame_height, frame_width, 3]");
  }
  if (options.policy.kind == Policy::Kind::gate) {
    if (in.frames.empty()) fail("frames: the gate policy needs the last three camera frames [3, H, W, 3] U8");
    if (in.frame_height < 4 || in.frame_width < 4)  // the visual metric's 4 x 4 patch grid
      fail("frames: the gate policy needs frames of at least 4 x 4 pixels, got ", in.frame_height, " x ", in.frame_width);
  }
  if (out.action.empty()) fail("action: the output buffer is required");
  check_size("action", out.action.size(), chunk, "floats [horizon, action_dim]");
  if (!out.action_normalized.empty()) check_size("action_normalized", out.action_normalized.size(), chunk, "floats [horizon, action_dim]");
  if (!out.preview.empty()) check_size("preview", out.preview.size(), chunk, "floats [horizon, action_dim]");
  const int64_t modalities = int64_t(c.scheduler.modalities.size());
  if (!out.risk.empty()) check_size("risk", out.risk.size(), modalities, "floats [modalities]");
  if (!out.benefit.empty()) check_size("benefit", out.benefit.size(), int64_t(c.budgets.size()) * modalities, "floats [budgets, modalities]");
  if (options.deadline_ms < 0 || !std::isfinite(options.deadline_ms)) fail("deadline_ms: expected a positive number of milliseconds, got ", options.deadline_ms);
  if (options.allow_nonfinite) return;
  check_values("noise", in.noise);
  check_values("text", in.text);
  check_values("state", in.state);
  check_values("obs_latent", in.obs_latent);
}

void fill_context_mask(const Inputs& in, int64_t text_len, bool with_proprio, uint8_t* out) {
  for (int64_t i = 0; i < text_len; ++i) out[i] = in.text_mask.empty() ? 1 : uint8_t(in.text_mask[size_t(i)] != 0);
  if (with_proprio) out[text_len] = 1;
}

void normalize_state(const float* state, const std::vector<double>& mean, const std::vector<double>& std, float* out) {
  for (size_t i = 0; i < mean.size(); ++i) out[i] = float(std::clamp((double(state[i]) - mean[i]) / (std[i] + 1e-8), -5.0, 5.0));
}

std::vector<float> normalize_state(const std::vector<float>& state, const std::vector<double>& mean, const std::vector<double>& std) {
  std::vector<float> out(mean.size());
  normalize_state(state.data(), mean, std, out.data());
  return out;
}

void denormalize_action(const float* action, size_t count, const std::vector<double>& mean, const std::vector<double>& std, float* out) {
  const size_t dims = mean.size();
  for (size_t i = 0; i < count; ++i) out[i] = float(double(action[i]) * (std[i % dims] + 1e-8) + mean[i % dims]);
}

}  // namespace wam
