// safetensors files: a validating reader over a read-only memory map, and a writer.
//
// The reader enforces the format strictly (the hardening safetensors itself went through):
//   - an 8-byte little-endian header length N with N <= 100,000,000 and N <= file size - 8;
//   - the header is UTF-8 JSON, an object; trailing spaces (padding) are allowed; no duplicate keys;
//   - `__metadata__`, if present, maps strings to strings;
//   - every other key is a tensor {"dtype", "shape", "data_offsets": [BEGIN, END]} with a known dtype,
//     non-negative dims, and element count and byte size computed with overflow checks;
//   - taken in offset order (the header's key order is free) the ranges start at 0, are contiguous, never
//     overlap, and each END - BEGIN equals the computed byte size;
//   - the last END + 8 + N equals the file length exactly (no trailing bytes);
//   - rank-0 and zero-size tensors are accepted.
// Every error is a wam::Error whose message starts with the file's path.
#pragma once

#include <filesystem>
#include <functional>
#include <map>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "base/tensor.h"

namespace wam {

struct SafetensorsEntry {
  std::string name;
  DType dtype;
  Shape shape;
  uint64_t begin = 0;  // byte offsets within the data section
  uint64_t end = 0;
};

class SafetensorsFile {
 public:
  // Maps and validates `path`. Throws wam::Error ("<path>: <what is wrong>").
  static SafetensorsFile open(const std::filesystem::path& path);

  const std::filesystem::path& path() const { return path_; }
  const std::map<std::string, std::string>& metadata() const { return metadata_; }
  const std::vector<SafetensorsEntry>& entries() const { return entries_; }  // in offset order
  bool contains(const std::string& name) const { return index_.count(name) != 0; }
  const SafetensorsEntry& entry(const std::string& name) const;  // throws naming the file and tensor
  // A read-only view into the mapping (no copy); keeps the mapping alive.
  Tensor tensor(const std::string& name) const;
  uint64_t file_size() const { return file_size_; }
  // Reads the whole file into memory and into this mapping's page tables, so that a first pass over the
  // tensors (an engine's first call) does not fault page by page. Throws naming the file on a read error.
  void prefault() const;
  // Locks the whole mapping in memory (mlock, which also faults it in), so that memory pressure cannot page
  // the weights out between calls; unlocked when the mapping goes. Throws naming the file, the bytes asked for
  // and RLIMIT_MEMLOCK when the system refuses.
  void lock() const;

 private:
  std::filesystem::path path_;
  std::shared_ptr<const void> mapping_;  // owns the mmap
  const std::byte* data_ = nullptr;      // start of the data section
  uint64_t file_size_ = 0;
  std::map<std::string, std::string> metadata_;
  std::vector<SafetensorsEntry> entries_;
  std::map<std::string, size_t> index_;
};

// The writers below start the data section kDataAlignment bytes into the file (padding the header), so a
// tensor whose offset is a multiple of it is that aligned in a mapping of the file.
constexpr uint64_t kDataAlignment = 64;

// Writes `tensors` (in the given order, which is also the offset order) and `metadata` to `path`.
// The file is written unnamed (O_TMPFILE) in `path`'s directory, named `<path>.tmp-<pid>` once complete and
// renamed over `path`, so neither a failure nor a killed process leaves a partial file (or any file) behind.
// Without O_TMPFILE the temporary is named from the start and removed on failure. Throws wam::Error naming
// the path.
void write_safetensors(const std::filesystem::path& path,
                       const std::vector<std::pair<std::string, Tensor>>& tensors,
                       const std::map<std::string, std::string>& metadata = {});

// Streams tensors into a new safetensors file without holding them all in memory: the header comes from
// `specs`; `fill(i, bytes)` writes tensor i's bytes (sized to it) in order. Same atomicity as above.
struct TensorSpec {
  std::string name;
  DType dtype;
  Shape shape;
};
void write_safetensors_streamed(const std::filesystem::path& path, const std::vector<TensorSpec>& specs,
                                const std::map<std::string, std::string>& metadata,
                                const std::function<void(size_t index, std::vector<std::byte>& bytes)>& fill);

// A set of tensors drawn from one file or from an HF sharded checkpoint
// (`model.safetensors.index.json` with {"metadata": {...}, "weight_map": {name: shard}} and its shards), seen
// as one. Sharded: every shard named in the index must exist inside the same directory (plain file names, no
// paths), every tensor the index names must be in the shard it names, and every tensor in a shard must be in
// the index.
class WeightStore {
 public:
  static WeightStore open_file(const std::filesystem::path& path);
  static WeightStore open_index(const std::filesystem::path& index_path);

  std::vector<std::string> names() const;  // sorted
  bool contains(const std::string& name) const { return where_.count(name) != 0; }
  const SafetensorsEntry& entry(const std::string& name) const;
  Tensor tensor(const std::string& name) const;
  const std::filesystem::path& file_of(const std::string& name) const;  // for error messages
  size_t size() const { return where_.size(); }
  const std::vector<SafetensorsFile>& files() const { return files_; }

 private:
  std::vector<SafetensorsFile> files_;
  std::map<std::string, size_t> where_;  // tensor name -> index into files_
};

}  // namespace wam
