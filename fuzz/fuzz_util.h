// What the fuzz targets share: a scratch directory per process where the fuzzed bytes become files (the
// loaders read paths, not buffers), the multi-file layout of the export target, and the one rule of every
// target: only wam::Error may leave a loader. Anything else (another exception, a crash, a sanitizer report,
// a leaked file descriptor) is a finding.
#pragma once

#include <cstddef>
#include <cstdint>
#include <filesystem>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "base/error.h"

namespace wam::fuzz {

// An empty directory of this process, in /dev/shm when there is one (no disk writes per input).
const std::filesystem::path& scratch_dir();
// Empties the scratch directory.
void clear_scratch();
// Writes `bytes` to scratch_dir() / `relative` (creating parent directories) and returns the path.
std::filesystem::path write_scratch(const std::string& relative, std::string_view bytes);

// The export target's input: files separated by kFileMark followed by one byte that picks the file's name
// from export_file_names() (modulo its size). Bytes before the first mark are ignored; a name given twice
// keeps its last contents.
inline constexpr std::string_view kFileMark = "\xff" "WAMFILE";
const std::vector<std::string>& export_file_names();
std::vector<std::pair<std::string, std::string>> split_files(std::string_view input);
std::string join_files(const std::vector<std::pair<std::string, std::string>>& files);  // the inverse, for seeds

// Open file descriptors of this process; aborts with a message when the count grew past `before`.
size_t open_fd_count();
void check_fds(size_t before);

// Runs `body`, swallowing wam::Error (the expected outcome of a bad input); aborts if the input leaked a
// file descriptor. Other exceptions propagate: libFuzzer reports them as a crash with their what().
template <class F>
int run_one(F&& body) {
  const size_t before = open_fd_count();
  try {
    body();
  } catch (const Error&) {
  }
  check_fds(before);
  return 0;
}

}  // namespace wam::fuzz
