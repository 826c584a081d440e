#include "graph/passes/fusion.h"

#include "graph/passes/constant_folding.h"
#include "graph/passes/dead_code.h"
#include "graph/passes/hoisting.h"
#include "graph/passes/lora_fusion.h"
#include "graph/builders/wan_vae.h"
#include "importer/safetensors.h"
#include "importer/wan_vae.h"
#include "tests/graph/passes/pass_test_util.h"
#include "tests/kernels/kernel_test_util.h"
#include "tests/wan_vae_checkpoint.h"
#include "tests/test_util.h"

namespace wam {
namespace {

using testing::all_close;
using testing::count_ops;

TEST(Fusion, FusesEveryBlockOfAFoldedStepAndKeepsItsOutputs) {
  testing::PassFixture f;
  ModelGraphs graphs = f.model->student_graphs();
  run_lora_fusion(graphs.prologue, f.ctx);
  run_lora_fusion(graphs.step, f.ctx);
  run_hoisting(graphs.prologue, graphs.step, f.ctx);
  Graph step = graphs.step;
  run_constant_folding(step, f.ctx, {{"t", Tensor::from_f32({1}, {0.75f})}, {"r", Tensor::from_f32({1}, {0.25f})}});
  run_dead_code_elimination(step, f.ctx);
  TensorMap in = f.step_inputs(step, 0.75, 0.25);
  TensorMap pro_in = {{"text", f.inputs.text}, {"context_mask", f.prologue.at("context_mask")}, {"obs_latent", f.inputs.obs_latent},
                      {"state", Tensor::from_f32({f.model->config.proprio_dim},
                                                 normalize_state(f.inputs.state.to_f32(), f.model->stats.state_mean, f.model->stats.state_std))}};
  for (auto& [name, t] : run_reference(graphs.prologue, f.ctx.resolve_weights(graphs.prologue), pro_in)) in[name] = t;
  in.erase("t"), in.erase("r");
  const TensorMap before = run_reference(step, f.ctx.resolve_weights(step), in);

  run_fusion(step, f.ctx);
  const int64_t layers = f.model->config.action.num_layers;
  EXPECT_EQ(f.ctx.report["fusion.merged_projections"], 3 * layers);  // self-attention q, k, v
  EXPECT_EQ(f.ctx.report["fusion.linear_gelu"], layers);             // ffn.0
  EXPECT_EQ(f.ctx.report["fusion.gated_residual"], 2 * layers);      // self_attn.o, ffn.2
  EXPECT_EQ(f.ctx.report["fusion.layer_norm_modulate"], 2 * layers); // norm1, norm2
  EXPECT_EQ(f.ctx.report["fusion.rms_norm_rope"], 2 * layers);       // q and k
  EXPECT_EQ(count_ops(step, Op::GeluTanh), 0);
  EXPECT_EQ(count_ops(step, Op::Rope), 0);
  const TensorMap after = run_reference(step, f.ctx.resolve_weights(step), in);
  for (const char* out : {"velocity", "hidden"})
    EXPECT_TRUE(all_close(after.at(out), before.at(out), testing::kAtol, testing::kRtol)) << out;
}

// A Linear whose output has a second reader cannot absorb its GELU; a LayerNorm with affine weights is not
// the AdaLN pattern; a single projection has nothing to merge with.
TEST(Fusion, LeavesNearMissesAlone) {
  Graph g("near-miss");
  TensorMap weights = {{"w", Tensor::from_f32({2, 2}, {1, 2, 3, 4})}, {"b", Tensor::from_f32({2}, {0, 1})},
                       {"lw", Tensor::from_f32({2}, {1, 1})}, {"lb", Tensor::from_f32({2}, {0, 0})}};
  const ValueId x = g.add_input("x", DType::F32, {3, 2});
  const ValueId lin = g.add_node(Op::Linear, "lin", {x, g.add_weight("w", {2, 2}), g.add_weight("b", {2})});
  const ValueId gelu = g.add_node(Op::GeluTanh, "gelu", {lin});
  const ValueId ln = g.add_node(Op::LayerNorm, "ln", {x, g.add_weight("lw", {2}), g.add_weight("lb", {2})}, Attrs().set("eps", 1e-6));
  const ValueId s = g.add_constant("s", Tensor::from_f32({2}, {2, 3}));
  const ValueId mod = g.add_node(Op::Add, "mod", {g.add_node(Op::Mul, "scaled", {ln, s}), s});
  g.add_output("gelu", gelu);
  g.add_output("lin", lin);  // a second reader of the Linear's output
  g.add_output("mod", mod);
  const TensorMap in = {{"x", Tensor::from_f32({3, 2}, {1, -1, 0.5f, 2, -3, 0})}};
  const TensorMap before = run_reference(g, weights, in);
  PassContext ctx;
  ctx.weights = &weights;
  run_fusion(g, ctx);
  EXPECT_TRUE(ctx.report.empty()) << ctx.report.begin()->first;
  EXPECT_EQ(g.nodes().size(), 5u);
  const TensorMap after = run_reference(g, weights, in);
  for (const auto& [name, t] : before) EXPECT_TRUE(all_close(after.at(name), t, 0, 0)) << name;
}

// The Wan2.2 VAE encoder's blocks: every RMS-norm + SiLU pre-activation (two per residual block, and the head's)
// and every conv whose output only meets a skip connection (each block's second conv, and the downsampling
// conv of stages 0-2 with its shortcut) fuse; the graph computes the same, bit for bit on the reference.
TEST(Fusion, FusesTheVaeEncodersNormsAndSkipConnections) {
  const testing::TempDir dir;
  write_safetensors(dir / "vae.safetensors", testing::wan_vae_checkpoint(8, 4, 21), {});
  const WanVaeEncoder vae = load_wan_vae_encoder(dir / "vae.safetensors");
  Graph g = build_wan_vae_encoder({vae.dim, vae.z, 32, 48, {0, 0.5f, -0.5f, 1}, {1, 2, 0.5f, 1}});
  const TensorMap in = {{"pixels", Tensor::from_f32({3, 1, 32, 48}, testing::random_floats(3 * 32 * 48, 3))}};
  const Tensor before = run_reference(g, vae.weights, in).at("obs_latent");
  PassContext ctx;
  ctx.weights = &vae.weights;
  run_fusion(g, ctx);
  EXPECT_EQ(ctx.report["fusion.rms_norm_silu"], 21);
  EXPECT_EQ(ctx.report["fusion.conv_residual"], 13);
  EXPECT_EQ(count_ops(g, Op::SiLU), 0);
  const Tensor after = run_reference(g, vae.weights, in).at("obs_latent");
  EXPECT_EQ(after.to_f32(), before.to_f32());
}

}  // namespace
}  // namespace wam
