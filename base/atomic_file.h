// Every file the engine writes (bundles, run outputs, traces, bench JSON and plots) appears whole or not at
// all: a reader never sees it partial, and a process killed mid-write leaves the destination as it was.
#pragma once

#include <cstddef>
#include <filesystem>
#include <functional>
#include <string>
#include <string_view>
#include <utility>

namespace wam {

// Sink handed to the writer: write(bytes, size) appends, failing with an Error that names the file.
class AtomicFileSink {
 public:
  void write(const void* data, size_t size);
  void write(std::string_view text) { write(text.data(), text.size()); }

 private:
  friend void write_file_atomically(const std::filesystem::path&, const std::function<void(AtomicFileSink&)>&);
  AtomicFileSink(int fd, std::string where) : fd_(fd), where_(std::move(where)) {}
  int fd_;
  std::string where_;
};

// Calls `fill` to write the file's bytes, then flushes them and renames them over `path`. On any error
// (thrown by `fill` or by the filesystem) nothing is left behind and `path` is unchanged.
void write_file_atomically(const std::filesystem::path& path, const std::function<void(AtomicFileSink&)>& fill);

// The same for bytes already in memory.
void write_file_atomically(const std::filesystem::path& path, std::string_view bytes);

}  // namespace wam
