// The --isa flag of the commands that run or inspect plans (run, bench, encode, inspect, label).
#pragma once

#include <optional>
#include <string>

#include "kernels/kernels.h"

namespace wam {

// Empty: none forced (the best this host supports, or WAM_ISA). Throws wam::Error naming --isa and the choices
// for an unknown name.
std::optional<kernels::Isa> parse_isa_flag(const std::string& name);

}  // namespace wam
