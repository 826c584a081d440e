// The Wan2.2 VAE's encoder on one frame, as a graph: the camera canvas's pixels in, FastWAM's observation
// latent out (../shared/specs/pixels.md 1.2, layer by layer). Its weights are importer/wan_vae.h's, in the
// engine's layout; activations are [H, W, C] (channels contiguous), so the convolutions are Conv2d and the
// 1x1 convolutions Linear.
#pragma once

#include <vector>

#include "graph/ir.h"

namespace wam {

struct WanVaeShape {
  int64_t dim = 0;             // base width (encoder.conv1's outputs)
  int64_t z = 0;               // latent channels
  int64_t height = 0, width = 0;  // the canvas, multiples of 16
  std::vector<float> latent_mean, latent_std;  // z each: the latent's normalization (observation.latent_*)
};

// Graph "encoder": input `pixels` F32 [3, 1, H, W] in [-1, 1] (the canvas as upstream's image tensor), output
// `obs_latent` F32 [z, 1, H/16, W/16] = (mu - mean) * (1 / std). Throws wam::Error for a canvas that is not a
// multiple of 16 or statistics of the wrong length.
Graph build_wan_vae_encoder(const WanVaeShape& shape);

}  // namespace wam
