// The avx512bf16 entries of the dispatch table (kernels/isa_tables.h).
#include "kernels/isa_tables.h"

namespace wam::kernels {

void fill_avx512bf16(KernelTable& table) { (void)table; }

}  // namespace wam::kernels
