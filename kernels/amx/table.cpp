// The amx entries of the dispatch table (kernels/isa_tables.h).
#include "kernels/isa_tables.h"

namespace wam::kernels {

void fill_amx(KernelTable& table) { (void)table; }

}  // namespace wam::kernels
