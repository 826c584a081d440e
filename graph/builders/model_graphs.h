// What a family's graph builder makes (graph/builders/fastwam.h, motus.h): the per-call prologue, the denoiser
// step, the scheduler and the image encoder, with the prologue inputs an episode keeps. graph/pipeline.h compiles
// them; nothing in it depends on the family.
#pragma once

#include <string>
#include <vector>

#include "graph/ir.h"

namespace wam {

struct ModelGraphs {
  Graph prologue{"prologue"};
  Graph step{"step"};
  Graph scheduler{"scheduler"};  // empty (no nodes) for a config without a scheduler
  // The prologue inputs that stay the same through an episode (the instruction): what depends on them alone
  // is computed once per instruction (graph/passes/instruction_split.h).
  std::vector<std::string> instruction_inputs;
  // The camera canvas's encoder (graph/builders/wan_vae.h), producing the prologue's `obs_latent`; empty (no
  // nodes) when the model is compiled without one.
  Graph encoder{"encoder"};
};

}  // namespace wam
