// A whole (small) file read into a string: config.json, stats.json, adapter_config.json. Errors name the file.
#pragma once

#include <filesystem>
#include <string>

namespace wam {

// Throws wam::Error "PATH: cannot open" (missing, unreadable) or "PATH: cannot read" (an error part way).
std::string read_text_file(const std::filesystem::path& path);

}  // namespace wam
