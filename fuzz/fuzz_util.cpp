#include "fuzz/fuzz_util.h"

#include <dirent.h>
#include <unistd.h>

#include <cstdio>
#include <cstdlib>
#include <fstream>

namespace wam::fuzz {
namespace {

namespace fs = std::filesystem;

struct Scratch {
  fs::path dir;
  Scratch() {
    const fs::path base = fs::is_directory("/dev/shm") ? fs::path("/dev/shm") : fs::temp_directory_path();
    std::string pattern = (base / "wam-fuzz-XXXXXX").string();
    if (!::mkdtemp(pattern.data())) {
      std::perror("wam fuzz: mkdtemp");
      std::abort();
    }
    dir = pattern;
  }
  ~Scratch() {
    std::error_code ec;
    fs::remove_all(dir, ec);
  }
};

Scratch& scratch() {
  static Scratch s;
  return s;
}

}  // namespace

const fs::path& scratch_dir() { return scratch().dir; }

void clear_scratch() {
  for (const auto& entry : fs::directory_iterator(scratch_dir())) fs::remove_all(entry.path());
}

fs::path write_scratch(const std::string& relative, std::string_view bytes) {
  const fs::path path = scratch_dir() / relative;
  fs::create_directories(path.parent_path());
  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), std::streamsize(bytes.size()));
  if (!out) {
    std::fprintf(stderr, "wam fuzz: cannot write %s\n", path.c_str());
    std::abort();
  }
  return path;
}

const std::vector<std::string>& export_file_names() {
  static const std::vector<std::string> names = {
      "config.json",
      "model.safetensors",
      "adapter/adapter_config.json",
      "adapter/adapter_model.safetensors",
      "scheduler.safetensors",
      "stats.json",
      "model.safetensors.index.json",
      "model-00001-of-00002.safetensors",
      "model-00002-of-00002.safetensors",
  };
  return names;
}

std::vector<std::pair<std::string, std::string>> split_files(std::string_view input) {
  std::vector<std::pair<std::string, std::string>> files;
  size_t mark = input.find(kFileMark);
  while (mark != std::string_view::npos) {
    const size_t name_at = mark + kFileMark.size();
    if (name_at >= input.size()) break;
    const std::string& name = export_file_names()[size_t(uint8_t(input[name_at])) % export_file_names().size()];
    const size_t begin = name_at + 1;
    const size_t next = input.find(kFileMark, begin);
    const std::string_view body = input.substr(begin, next == std::string_view::npos ? std::string_view::npos : next - begin);
    std::erase_if(files, [&](const auto& f) { return f.first == name; });
    files.emplace_back(name, std::string(body));
    mark = next;
  }
  return files;
}

std::string join_files(const std::vector<std::pair<std::string, std::string>>& files) {
  std::string out;
  for (const auto& [name, body] : files) {
    size_t id = 0;
    while (id < export_file_names().size() && export_file_names()[id] != name) ++id;
    if (id == export_file_names().size()) fail("fuzz: '", name, "' is not one of the export target's file names");
    out.append(kFileMark).push_back(char(id));
    out.append(body);
  }
  return out;
}

size_t open_fd_count() {
  DIR* dir = ::opendir("/proc/self/fd");
  if (!dir) return 0;
  size_t count = 0;
  while (::readdir(dir)) ++count;
  ::closedir(dir);
  return count;
}

void check_fds(size_t before) {
  const size_t after = open_fd_count();
  if (after > before) {
    std::fprintf(stderr, "wam fuzz: the input leaked %zu file descriptor(s)\n", after - before);
    std::abort();
  }
}

}  // namespace wam::fuzz
