// The denoising schedule of a budget (DESIGN.md): u_i = 1 - i/K, sigma_i = shift u_i / (1 + (shift - 1) u_i),
// i = 0..K, so sigma_0 = 1 (noise) and sigma_K = 0 (data). The compiler folds one step per interval of it and
// the runtime walks it: both read it from here.
#pragma once

#include <vector>

namespace wam {

std::vector<double> schedule_sigmas(int budget, double shift);  // throws wam::Error for budget < 1

}  // namespace wam
