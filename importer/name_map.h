// Name maps: from a checkpoint's tensor naming to the engine's canonical names, which are FastWAM's own
// state-dict names (Wan's original names inside each expert). Per family; fastwam is the first.
#pragma once

#include <string>

namespace wam {

// Canonical name of `name`, which may be canonical already or in diffusers' WanTransformer3DModel naming
// under the same `mixtures.<expert>.` prefix (docs/export-format.md lists the pairs). Works on tensor names
// (`...attn1.to_q.weight`) and on module paths (`...attn1.to_q`) alike.
std::string fastwam_canonical_name(const std::string& name);

}  // namespace wam
