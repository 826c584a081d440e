// Name maps: from a checkpoint's tensor naming to the engine's canonical names, per family: fastwam's are
// FastWAM's own state-dict names (Wan's original names inside each expert), motus's its experts' first
// state-dict names (`video_model.wan_model.*`, `action_expert.*`, `und_expert.*`).
#pragma once

#include <string>

namespace wam {

// Canonical name of `name`, which may be canonical already or in diffusers' WanTransformer3DModel naming
// under the same `mixtures.<expert>.` prefix (docs/export-format.md lists the pairs). Works on tensor names
// (`...attn1.to_q.weight`) and on module paths (`...attn1.to_q`) alike.
std::string fastwam_canonical_name(const std::string& name);

// What a tensor of a Motus checkpoint is to the engine (docs/export-format.md, "motus names"). Motus's
// state_dict() repeats every expert under the handles its modules keep on it (VideoModule, UndModule and
// ActionModule) and holds the VLM it runs for the und stream's input; those are recognised here, by rule.
struct MotusName {
  enum class Kind {
    weight,   // a canonical name (or an unknown one, which the export's checks then report as unused)
    alias,    // the same parameter as `canonical` under a module's handle
    ignored,  // not part of what the engine runs
  };
  Kind kind = Kind::weight;
  std::string canonical;  // weight: the name itself; alias: the canonical name it repeats
  std::string rule;       // alias and ignored: which rule matched, as reported
};
MotusName motus_name(const std::string& name);

}  // namespace wam
