#include "importer/confined_path.h"

#include <algorithm>
#include <string>

#include "base/error.h"

namespace wam {

namespace fs = std::filesystem;

bool path_is_within(const fs::path& inner, const fs::path& outer) {
  const auto [outer_end, inner_pos] = std::mismatch(outer.begin(), outer.end(), inner.begin(), inner.end());
  (void)inner_pos;
  return outer_end == outer.end();
}

fs::path confined_path(const fs::path& dir, const fs::path& name) {
  const fs::path path = dir / name;
  const std::string where = path.string();
  if (name.empty()) fail(dir.string(), ": an empty file name");
  if (name.native().find('\0') != std::string::npos) fail(dir.string(), ": a file name holds a NUL byte");
  if (name.is_absolute()) fail(where, ": an absolute path; files of an export are named relative to its directory");
  for (const fs::path& part : name)
    if (part == "..") fail(where, ": '..' leads out of the export directory ", dir.string());

  std::error_code ec;
  const fs::path real = fs::canonical(path, ec);
  if (ec) return path;  // missing: the caller says what the file is for
  const fs::path real_dir = fs::canonical(dir, ec);
  if (ec) fail(dir.string(), ": cannot resolve the export directory: ", ec.message());
  if (!path_is_within(real, real_dir))
    fail(where, ": resolves to ", real.string(), ", outside the export directory ", real_dir.string(),
         " (copy the file in, e.g. cp -L, instead of linking to it)");
  if (!fs::is_regular_file(real, ec)) fail(where, ": not a regular file");
  return path;
}

}  // namespace wam
