// The Wan2.2 VAE's encoder, as FastWAM runs it on one camera canvas (../shared/specs/pixels.md section 1): the
// checkpoint upstream downloads (Wan2.2_VAE.safetensors, DiffSynth-Studio's conversion of Wan2.2_VAE.pth, or
// `scripts/import-fastwam vae`'s), read and checked tensor by tensor, then reduced to what one frame uses and
// put in the engine's layout:
//   - a causal 3x3x3 conv sees two zero frames before the one real frame, so only its last temporal tap acts:
//     W[:, :, 2], stored [Co, 3, 3, Ci] (Conv2d's layout);
//   - 1x1x1 and 1x1 convs become Linear weights [Co, Ci];
//   - the encoder's first conv also has its input channels reordered: upstream's patchify orders a 2x2 patch
//     (channel, column offset, row offset), the engine's Patchify (channel, row offset, column offset);
//   - of the last 1x1 conv (`conv1`, 2z -> 2z) only the rows of mu are kept (log-variance is unused);
//   - the two temporal convs (`time_conv`) never run on one frame, and the decoder and `conv2` are never run:
//     they are ignored (checked for shape when present, so a file of another model is still refused).
#pragma once

#include <filesystem>
#include <string>

#include "base/tensor.h"

namespace wam {

struct WanVaeEncoder {
  std::filesystem::path file;
  int64_t dim = 0;      // the encoder's base width: encoder.conv1's outputs (160 in the release)
  int64_t z = 0;        // latent channels: half of encoder.head.2's outputs (48 in the release)
  bool prefixed = false;  // the file's names carry FastWAM's `model.` prefix
  int64_t ignored = 0;  // tensors of the file not used on one frame (decoder, conv2, time_conv)
  TensorMap weights;    // "vae.<upstream name>" -> F32 tensor in the engine's layout (above)
};

// Reads `file` (safetensors, F32, BF16 or F16 tensors, names with or without `model.`). Throws wam::Error
// naming the file and the tensor for a missing, misshapen, unknown or non-float tensor.
WanVaeEncoder load_wan_vae_encoder(const std::filesystem::path& file);

}  // namespace wam
