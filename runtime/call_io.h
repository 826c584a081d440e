// The tensors of one policy call (docs/run-io.md). Inputs (F32): `noise` [H, A], `text` [L, text_dim],
// optional `text_mask` [L] (F32 or U8, nonzero = valid; default all valid), `state` [proprio_dim] in robot
// units, `obs_latent` [in_dim, 1, latent_h, latent_w]. Outputs: `action` [H, A] in robot units,
// `action_normalized` [H, A], `preview` [H, A], `budget` [1] (I32).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include "base/tensor.h"
#include "graph/model_config.h"
#include "wam/wam.hpp"

namespace wam {

struct CallInputs {
  Tensor noise, text, text_mask, state, obs_latent;  // text_mask is U8 here
  Tensor frames;                                     // U8 [3, H, W, 3] (the gate policy), or empty
};

// Validates `given` (names, dtypes, shapes: errors name the tensor) and fills in every input it lacks from
// `seed`; the filled-in ones are added to `generated` (so that a run can be reproduced). Unknown names are
// an error. `frames` (U8 [3, H, W, 3], the gate policy's camera frames) is generated, 3 x 48 x 64 x 3, only if
// `need_frames`.
CallInputs complete_inputs(const ModelConfig& config, const TensorMap& given, uint64_t seed, TensorMap& generated,
                           bool need_frames = false);

// Output tensors of one call with the Outputs views over them (tools and tests; embedders bring their own).
struct CallOutputs {
  Tensor action, action_normalized, preview, risk, benefit;  // F32 [H, A] x 3, [M], [B, M]
  Outputs view;
  explicit CallOutputs(const ModelConfig& config);  // copies share the tensors (and so the views stay valid)
  // The tensors a run writes to its output file (docs/run-io.md), with budget and evaluations as I32 [1].
  std::vector<std::pair<std::string, Tensor>> tensors() const;
};

// Whether `name` is one of the tensors a `wam run` output file holds beside the call's inputs (action,
// action_normalized, preview, risk, benefit, budget, evaluations, canvas): what reading such a file back as
// inputs passes over (docs/run-io.md).
bool is_run_output(const std::string& name);

// Views of `inputs` for a policy call (the tensors must outlive the views).
Inputs input_views(const CallInputs& inputs);

// Checks a call's memory against the model's shapes: every input's size (text_mask and frames may be empty;
// frames are needed by the gate policy), every non-empty output's size, and, unless `allow_nonfinite`, that
// every float input is finite and within +-kInputLimit. Errors name the tensor and the first bad index.
void check_call(const ModelConfig& config, const Inputs& inputs, const Outputs& outputs, const RunOptions& options);
// Beyond this magnitude a value overflows float32 in the first norms (x^2), so it is not a usable input.
constexpr float kInputLimit = 1e18f;
// Throws unless every value is finite (the check of outputs, after a call).
void check_finite(const char* name, const float* data, size_t count);

// The attention masks of a call: `text_mask` (all valid when empty) as 0 / 1 into out[0, L), and for the
// context mask [L + 1] (with_proprio) a final 1 for the proprio token, which is always attended.
void fill_context_mask(const Inputs& inputs, int64_t text_len, bool with_proprio, uint8_t* out);

// z-score with the export's statistics (docs/export-format.md, stats.json); state is clamped to +-5 after
// normalizing, as FastWAM does.
void normalize_state(const float* state, const std::vector<double>& mean, const std::vector<double>& std, float* out);
void denormalize_action(const float* action, size_t count, const std::vector<double>& mean, const std::vector<double>& std, float* out);
std::vector<float> normalize_state(const std::vector<float>& state, const std::vector<double>& mean, const std::vector<double>& std);

}  // namespace wam
