// Internal to kernels/avx2/: the fused attention kernel that table.cpp puts in the dispatch table.
#pragma once

#include "kernels/kernels.h"

namespace wam::kernels::avx2 {

void attention_online(const AttentionArgs& args);  // f32_attention_online__avx2

}  // namespace wam::kernels::avx2
