#include "tools/budget_list.h"

#include <algorithm>
#include <stdexcept>

#include "base/error.h"

namespace wam {

std::vector<int> parse_budget_list(const std::string& text) {
  std::vector<int> out;
  size_t pos = 0;
  while (pos <= text.size()) {
    const size_t comma = std::min(text.find(',', pos), text.size());
    const std::string part = text.substr(pos, comma - pos);
    const size_t dash = part.find('-');
    try {
      size_t used = 0;
      const int first = std::stoi(part.substr(0, dash), &used);
      if (used != (dash == std::string::npos ? part.size() : dash)) throw std::invalid_argument(part);
      int last = first;
      if (dash != std::string::npos) {
        last = std::stoi(part.substr(dash + 1), &used);
        if (used != part.size() - dash - 1) throw std::invalid_argument(part);
      }
      if (first < 1 || last < first) throw std::invalid_argument(part);
      for (int k = first; k <= last; ++k)
        if (std::find(out.begin(), out.end(), k) == out.end()) out.push_back(k);
    } catch (const std::logic_error&) {
      fail("--budgets: expected a list like 1-10 or 1,2,4, got '", text, "'");
    }
    pos = comma + 1;
  }
  std::sort(out.begin(), out.end());
  return out;
}

}  // namespace wam
