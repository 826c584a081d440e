// --budgets of `wam convert` and `wam bench`: "1-10", "1,2,4" or "1-4,8" -> the budgets, ascending, each once.
#pragma once

#include <string>
#include <vector>

namespace wam {

// Throws wam::Error naming --budgets for anything that is not a list of budgets K >= 1 and ranges K1-K2.
std::vector<int> parse_budget_list(const std::string& text);

}  // namespace wam
