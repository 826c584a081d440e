// Graph builder of the fastwam family (docs/fastwam.md): the per-call prologue (context embedding, the video
// prefix pass and its per-layer K/V), the denoiser step u(x_t, t, r; c) of the action expert (which, as
// upstream's, computes its cross-attention K/V from the embedded context; the compiler hoists them), and the
// risk-benefit scheduler. The graphs say what the model computes, not how to compute it fast.
#pragma once

#include "graph/builders/blocks.h"
#include "graph/builders/model_graphs.h"
#include "graph/ir.h"
#include "graph/model_config.h"

namespace wam {

struct FastWamOptions {
  LoraMap lora;         // adapters on base projections (empty: none)
  bool interval = true; // the student's interval branch (if the config has one); false builds the teacher (r ignored)
};

ModelGraphs build_fastwam(const ModelConfig& config, const FastWamOptions& options);

// The scheduler's input features alone: the scheduler graph's inputs in, `features.<group>` out (one per feature
// group), built from the same ops as the scheduler graph's front. Any config has it, with or without a scheduler
// (the offline labels record the features of models that have none yet); it reads no weights.
Graph build_fastwam_features(const ModelConfig& config);

// The scheduler's feature groups for fastwam, in token order (docs/fastwam.md), with their widths.
std::vector<std::pair<std::string, int64_t>> fastwam_feature_groups(const ModelConfig& config);

// The modalities fastwam denoises at inference, in the scheduler's order: its actions alone (FastWAM does not
// denoise future video at inference), whose valid coordinates are the whole [horizon, action_dim] chunk.
std::vector<std::string> fastwam_modalities();

}  // namespace wam
