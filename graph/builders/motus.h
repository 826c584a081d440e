// Graph builder of the motus family (docs/motus.md): the per-call prologue (the embedded T5 text, the und stream's
// input tokens from the VLM features, the state token) and one evaluation u(z, a, t) of the three experts, video,
// action and und, in one joint attention per layer, denoising the video latent and the action chunk together. As
// upstream's, the step computes every layer's cross-attention K/V from the embedded text (the compiler hoists them).
// The graphs say what the model computes, not how to compute it fast. A motus model is a teacher so far: no LoRA,
// no interval branch, no scheduler (issue 22).
#pragma once

#include <string>
#include <utility>
#include <vector>

#include "graph/builders/model_graphs.h"
#include "graph/model_config.h"

namespace wam {

// Throws unless config.family is "motus".
ModelGraphs build_motus(const ModelConfig& config);

// The checkpoint-name prefix of each expert, in the joint attention's stream order, and its config section.
std::vector<std::pair<std::string, std::string>> motus_experts();  // {"video_model.wan_model", "video"}, ...

}  // namespace wam
