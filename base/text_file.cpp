#include "base/text_file.h"

#include <fstream>
#include <sstream>

#include "base/error.h"

namespace wam {

std::string read_text_file(const std::filesystem::path& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) fail(path.string(), ": cannot open");
  std::ostringstream text;
  text << in.rdbuf();
  if (in.bad()) fail(path.string(), ": cannot read");
  return text.str();
}

}  // namespace wam
