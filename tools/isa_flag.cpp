#include "tools/isa_flag.h"

#include "base/error.h"

namespace wam {

std::optional<kernels::Isa> parse_isa_flag(const std::string& name) {
  if (name.empty()) return std::nullopt;
  const std::optional<kernels::Isa> isa = kernels::isa_from_name(name);
  if (!isa) fail("--isa: unknown ISA '", name, "' (expected portable, avx2, avx512, avx512bf16 or amx)");
  return isa;
}

}  // namespace wam
