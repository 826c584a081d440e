// Fusion: fewer, larger kernels for the same arithmetic. Run after LoRA fusion, hoisting and interval
// folding, when the modulation vectors are constants. Rewrites, each only when every intermediate has no
// other reader (a near miss is left alone):
//   1. projections reading the same input   Linear(x, Wq, bq), Linear(x, Wk, bk), ...  -> one Linear over the
//      concatenated weight `<Wq>:merged` (rows q | k | ..., a recipe in the context's derived weights) and a
//      Slice per original output (q/k/v of self-attention; cross-attention's q reads its own input and stays
//      alone);
//   2. Linear(x, W, b) -> GeluTanh                              -> LinearGeluTanh
//   3. Add(r, Mul(g, Linear(x, W, b))), g of shape [N]          -> LinearGatedResidual(x, W, b, r, g)
//   4. Add(Mul(LayerNorm(x), s), t), LayerNorm without affine   -> LayerNormScaleShift(x, s, t)
//   5. Rope(RMSNorm(x, w), cos, sin)                            -> RMSNormRope(x, w, cos, sin)
//   6. SiLU(RMSNorm(x, w))                                      -> RMSNormSiLU(x, w)     (the VAE's conv blocks)
//   7. Add(r, Conv2d(x, W, b)), r of the conv's shape           -> Conv2dResidual(x, W, b, r)
// Outputs keep their names. Reports "fusion.<rule>" counts.
#pragma once

#include "graph/passes/pass.h"

namespace wam {

void run_fusion(Graph& graph, PassContext& ctx);

}  // namespace wam
