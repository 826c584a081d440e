// LoRA fusion: rewrites the explicit low-rank side path that builders emit for an adapted projection,
//   Add(Linear(x, W, b), Affine(Linear(Linear(x, A), B [, bd]), alpha = s, beta = 0)),
// into one Linear(x, W', b') with W' = W + s B A (computed in fp32 with double accumulation, before any cast
// to a smaller dtype) and b' = b + s bd. The fused tensors are recipes in the context's derived weights,
// `<W>:lora_fused` / `<b>:lora_fused`, computed when read; the base tensors stay (the teacher needs them). A near miss (another x
// on the side path, shapes that do not chain, a non-zero beta, a side path with another reader) is left
// alone. Reports "lora.applied".
#pragma once

#include "graph/passes/pass.h"

namespace wam {

void run_lora_fusion(Graph& graph, PassContext& ctx);

// W + s B A in double accumulation: w [out, in], down [rank, in], up [out, rank]; returns [out, in] F32.
Tensor fuse_lora_weight(const Tensor& w, const Tensor& down, const Tensor& up, double scale);

}  // namespace wam
