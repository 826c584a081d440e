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

namespace wam {

struct CallInputs {
  Tensor noise, text, text_mask, state, obs_latent;  // text_mask is U8 here
};

// Validates `given` (names, dtypes, shapes: errors name the tensor) and fills in every input it lacks from
// `seed`; the filled-in ones are added to `generated` (so that a run can be reproduced). Unknown names are
// an error.
CallInputs complete_inputs(const ModelConfig& config, const TensorMap& given, uint64_t seed, TensorMap& generated);

// z-score with the export's statistics (docs/export-format.md, stats.json).
std::vector<float> normalize_state(const std::vector<float>& state, const std::vector<double>& mean, const std::vector<double>& std);
std::vector<float> denormalize_action(const std::vector<float>& action, const std::vector<double>& mean, const std::vector<double>& std,
                                      int64_t action_dim);

}  // namespace wam
