#include "importer/safetensors.h"

#include <fcntl.h>
#include <sys/mman.h>
#include <sys/resource.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <fstream>
#include <iterator>
#include <limits>
#include <nlohmann/json.hpp>
#include <set>
#include <string_view>
#include <tuple>

#include "base/atomic_file.h"
#include "base/error.h"
#include "importer/confined_path.h"
#include "importer/strict_json.h"

namespace wam {
namespace {

using nlohmann::json;

// The same cap the reference implementation uses: a header is metadata, never bulk data.
constexpr uint64_t kMaxHeaderBytes = 100'000'000;
constexpr std::string_view kMetadataKey = "__metadata__";

std::string errno_text(int err) { return std::strerror(err); }

// Named so that argument-dependent lookup cannot pick std::quoted instead.
std::string in_quotes(std::string_view text) { return cat('"', text, '"'); }

// Offset of the first byte that breaks UTF-8 (overlongs, surrogates and code points past U+10FFFF count as
// broken), or npos. nlohmann only checks inside strings; this covers every byte and gives a precise offset.
size_t first_invalid_utf8(std::string_view text) {
  const auto* bytes = reinterpret_cast<const unsigned char*>(text.data());
  const size_t size = text.size();
  size_t i = 0;
  while (i < size) {
    const unsigned char lead = bytes[i];
    if (lead < 0x80) {
      ++i;
      continue;
    }
    size_t length;
    uint32_t min_code;
    uint32_t code;
    if ((lead & 0xe0) == 0xc0) {
      length = 2, min_code = 0x80, code = lead & 0x1f;
    } else if ((lead & 0xf0) == 0xe0) {
      length = 3, min_code = 0x800, code = lead & 0x0f;
    } else if ((lead & 0xf8) == 0xf0) {
      length = 4, min_code = 0x10000, code = lead & 0x07;
    } else {
      return i;
    }
    if (size - i < length) return i;
    for (size_t k = 1; k < length; ++k) {
      if ((bytes[i + k] & 0xc0) != 0x80) return i;
      code = (code << 6) | (bytes[i + k] & 0x3f);
    }
    if (code < min_code || code > 0x10ffff || (code >= 0xd800 && code <= 0xdfff)) return i;
    i += length;
  }
  return std::string_view::npos;
}

std::string_view type_of(const json& value) { return value.type_name(); }

struct Header {
  std::map<std::string, std::string> metadata;
  std::vector<SafetensorsEntry> entries;  // sorted by offset
};

void parse_metadata(const json& value, std::map<std::string, std::string>& out) {
  if (!value.is_object()) fail(kMetadataKey, " must be an object of strings, got ", type_of(value));
  for (const auto& [key, item] : value.items()) {
    if (!item.is_string()) fail(kMetadataKey, "[", in_quotes(key), "] must be a string, got ", type_of(item));
    out.emplace(key, item.get<std::string>());
  }
}

SafetensorsEntry parse_entry(const std::string& name, const json& value) {
  const std::string what = cat("tensor ", in_quotes(name));
  if (!value.is_object()) fail(what, ": entry must be an object, got ", type_of(value));
  for (const auto& [key, item] : value.items()) {
    (void)item;
    if (key != "dtype" && key != "shape" && key != "data_offsets")
      fail(what, ": unknown field ", in_quotes(key), " (expected only dtype, shape, data_offsets)");
  }
  for (const char* field : {"dtype", "shape", "data_offsets"})
    if (!value.contains(field)) fail(what, ": missing field \"", field, "\"");

  SafetensorsEntry entry;
  entry.name = name;

  const json& dtype = value.at("dtype");
  if (!dtype.is_string()) fail(what, ": dtype must be a string, got ", type_of(dtype));
  const auto parsed_dtype = dtype_from_name(dtype.get<std::string>());
  if (!parsed_dtype) fail(what, ": unknown dtype ", in_quotes(dtype.get<std::string>()));
  entry.dtype = *parsed_dtype;

  const json& shape = value.at("shape");
  if (!shape.is_array()) fail(what, ": shape must be an array, got ", type_of(shape));
  for (size_t i = 0; i < shape.size(); ++i) {
    const json& dim = shape[i];
    // nlohmann stores non-negative integers as unsigned, negative ones as signed, and anything else
    // (fractions, exponents, integers past 2^64) as float.
    if (dim.is_number_unsigned()) {
      const uint64_t d = dim.get<uint64_t>();
      if (d > uint64_t(std::numeric_limits<int64_t>::max()))
        fail(what, ": shape[", i, "] = ", d, " does not fit in int64");
      entry.shape.push_back(int64_t(d));
    } else if (dim.is_number_integer()) {
      fail(what, ": negative dimension ", dim.get<int64_t>(), " at shape[", i, "]");
    } else {
      fail(what, ": shape[", i, "] must be a non-negative integer, got ", dim.dump());
    }
  }

  const json& offsets = value.at("data_offsets");
  if (!offsets.is_array() || offsets.size() != 2)
    fail(what, ": data_offsets must be an array of exactly 2 integers [BEGIN, END], got ", offsets.dump());
  for (size_t i = 0; i < 2; ++i)
    if (!offsets[i].is_number_unsigned())
      fail(what, ": data_offsets[", i, "] must be a non-negative integer, got ", offsets[i].dump());
  entry.begin = offsets[0].get<uint64_t>();
  entry.end = offsets[1].get<uint64_t>();
  if (entry.begin > entry.end) fail(what, ": data_offsets BEGIN ", entry.begin, " is greater than END ", entry.end);

  const uint64_t count = uint64_t(checked_numel(entry.shape, what));
  const uint64_t element = dtype_size(entry.dtype);
  if (count > std::numeric_limits<uint64_t>::max() / element)
    fail(what, ": byte size of ", dtype_name(entry.dtype), " shape ", shape_str(entry.shape), " overflows 64 bits");
  const uint64_t bytes = count * element;
  if (entry.end - entry.begin != bytes)
    fail(what, ": data_offsets [", entry.begin, ", ", entry.end, "] span ", entry.end - entry.begin, " bytes, but ",
         dtype_name(entry.dtype), " ", shape_str(entry.shape), " needs ", bytes);
  return entry;
}

// Validates the header text and the layout of the data section (`data_size` bytes after the header).
Header parse_header(std::string_view text, uint64_t data_size) {
  if (const size_t bad = first_invalid_utf8(text); bad != std::string_view::npos) {
    constexpr char kHex[] = "0123456789abcdef";
    const auto byte = static_cast<unsigned char>(text[bad]);
    fail("header is not valid UTF-8 (byte 0x", kHex[byte >> 4], kHex[byte & 15], " at header offset ", bad, ")");
  }
  // Writers pad the header with spaces to align the data; only that padding may follow the object.
  const size_t last = text.find_last_not_of(' ');
  const std::string_view body = last == std::string_view::npos ? std::string_view() : text.substr(0, last + 1);
  const json root = with_context("header", [&] { return parse_strict_json(body, "tensor name"); });
  if (!root.is_object()) fail("header is not a JSON object, got ", type_of(root));
  if (body.front() != '{' || body.back() != '}')
    fail("header has bytes other than space padding around the JSON object");

  Header header;
  for (const auto& [key, value] : root.items()) {
    if (key == kMetadataKey) {
      parse_metadata(value, header.metadata);
    } else {
      header.entries.push_back(parse_entry(key, value));
    }
  }

  // Key order is free; the layout is checked in offset order. END breaks ties so zero-size tensors sharing
  // an offset with the next tensor sort first; the name keeps the order deterministic.
  auto& entries = header.entries;
  std::sort(entries.begin(), entries.end(), [](const SafetensorsEntry& a, const SafetensorsEntry& b) {
    return std::tie(a.begin, a.end, a.name) < std::tie(b.begin, b.end, b.name);
  });
  for (size_t i = 0; i < entries.size(); ++i) {
    const SafetensorsEntry& e = entries[i];
    if (i == 0) {
      if (e.begin != 0) fail("first tensor ", in_quotes(e.name), " (in offset order) begins at ", e.begin, ", not 0");
      continue;
    }
    const SafetensorsEntry& prev = entries[i - 1];
    if (e.begin < prev.end)
      fail("tensor ", in_quotes(e.name), " [", e.begin, ", ", e.end, ") overlaps tensor ", in_quotes(prev.name), " [",
           prev.begin, ", ", prev.end, ")");
    if (e.begin > prev.end)
      fail("gap of ", e.begin - prev.end, " bytes between tensor ", in_quotes(prev.name), " (ends at ", prev.end,
           ") and tensor ", in_quotes(e.name), " (begins at ", e.begin, ")");
  }
  const uint64_t covered = entries.empty() ? 0 : entries.back().end;
  if (covered < data_size)
    fail(data_size - covered, " trailing bytes after the tensor data (data section is ", data_size,
         " bytes, tensors cover ", covered, ")");
  if (covered > data_size)
    fail("truncated data: tensor ", in_quotes(entries.back().name), " ends at data offset ", covered,
         " but the data section holds only ", data_size, " bytes");
  return header;
}

// Closes a file descriptor on every path out of a scope.
struct FdGuard {
  int fd;
  ~FdGuard() {
    if (fd >= 0) ::close(fd);
  }
};

}  // namespace

void SafetensorsFile::lock() const {
  if (::mlock(mapping_.get(), size_t(file_size_)) == 0) return;
  const int error = errno;
  struct rlimit limit {};
  std::string allowed = "unknown";
  if (::getrlimit(RLIMIT_MEMLOCK, &limit) == 0)
    allowed = limit.rlim_cur == RLIM_INFINITY ? std::string("unlimited") : cat(uint64_t(limit.rlim_cur), " bytes");
  fail(path_.string(), ": cannot lock its ", file_size_, " bytes in memory (mlock: ", errno_text(error),
       "); this process may lock ", allowed, " (RLIMIT_MEMLOCK): raise it (ulimit -l, LimitMEMLOCK= for a systemd "
       "service, or memlock in /etc/security/limits.conf) or run without locking");
}

void SafetensorsFile::prefault() const {
  auto* begin = static_cast<char*>(const_cast<void*>(mapping_.get()));
  // MADV_POPULATE_READ (Linux 5.14) faults the range in one call and reports a read error as EIO/EFAULT
  // rather than a SIGBUS; older kernels (EINVAL) fault it in through the reads below.
  if (::madvise(begin, size_t(file_size_), MADV_POPULATE_READ) != 0 && errno != EINVAL)
    fail(path_.string(), ": cannot read the file into memory: ", errno_text(errno));
  // Then one read per page, even of a populated range: on this host (a Firecracker VM) the first access to
  // each page still cost about 1 us after MADV_POPULATE_READ. A base bundle's first call took 1.5-1.9 s
  // instead of 0.71-0.78 s without these reads (warm: 0.62-0.71 s); they add about 1.5 s to a 4 GB load.
  const long page = ::sysconf(_SC_PAGESIZE);
  volatile const char* bytes = begin;
  char sum = 0;
  for (uint64_t offset = 0; offset < file_size_; offset += uint64_t(page)) sum = char(sum ^ bytes[offset]);
  static_cast<void>(sum);
}

SafetensorsFile SafetensorsFile::open(const std::filesystem::path& path) {
  const std::string where = path.string();
  SafetensorsFile file;
  file.path_ = path;

  // O_NONBLOCK: opening a FIFO would otherwise wait for a writer; it is rejected below as not a regular file.
  FdGuard fd{::open(path.c_str(), O_RDONLY | O_CLOEXEC | O_NONBLOCK)};
  if (fd.fd < 0) fail(where, ": cannot open: ", errno_text(errno));
  struct stat info;
  if (::fstat(fd.fd, &info) != 0) fail(where, ": cannot stat: ", errno_text(errno));
  if (!S_ISREG(info.st_mode)) fail(where, ": not a regular file");
  const uint64_t size = uint64_t(info.st_size);
  // Checked before mapping, which also rules out mmap of length 0 (EINVAL).
  if (size < 8) fail(where, ": file is ", size, " bytes, shorter than the 8-byte header length");

  void* address = ::mmap(nullptr, size_t(size), PROT_READ, MAP_PRIVATE, fd.fd, 0);
  if (address == MAP_FAILED) fail(where, ": cannot mmap: ", errno_text(errno));
  file.mapping_ =
      std::shared_ptr<const void>(address, [size](const void* p) { ::munmap(const_cast<void*>(p), size_t(size)); });
  file.file_size_ = size;
  const auto* base = static_cast<const std::byte*>(address);

  uint64_t header_size = 0;
  for (int i = 7; i >= 0; --i) header_size = (header_size << 8) | std::to_integer<uint64_t>(base[i]);
  if (header_size > kMaxHeaderBytes)
    fail(where, ": header length ", header_size, " exceeds the limit of ", kMaxHeaderBytes, " bytes");
  if (header_size > size - 8)
    fail(where, ": header length ", header_size, " exceeds the ", size - 8,
         " bytes that follow the length field (file truncated?)");

  const std::string_view text(reinterpret_cast<const char*>(base + 8), size_t(header_size));
  Header header = with_context(where, [&] { return parse_header(text, size - 8 - header_size); });
  file.data_ = base + 8 + header_size;
  file.metadata_ = std::move(header.metadata);
  file.entries_ = std::move(header.entries);
  for (size_t i = 0; i < file.entries_.size(); ++i) file.index_.emplace(file.entries_[i].name, i);
  return file;
}

const SafetensorsEntry& SafetensorsFile::entry(const std::string& name) const {
  const auto it = index_.find(name);
  if (it == index_.end()) fail(path_.string(), ": no tensor named ", in_quotes(name));
  return entries_[it->second];
}

Tensor SafetensorsFile::tensor(const std::string& name) const {
  const SafetensorsEntry& e = entry(name);
  const std::byte* data = data_ + e.begin;
  const size_t bytes = size_t(e.end - e.begin);
  // The format does not align tensors (a header length that is not a multiple of 8, or an I8 tensor before
  // an F32 one), and kernels may not read misaligned elements; such a tensor gets an aligned read-only copy.
  if (reinterpret_cast<uintptr_t>(data) % dtype_size(e.dtype) != 0) {
    auto copy = std::shared_ptr<std::byte[]>(new std::byte[bytes + 1]);
    std::memcpy(copy.get(), data, bytes);
    return Tensor::borrow(e.dtype, e.shape, copy.get(), std::shared_ptr<const void>(copy, copy.get()));
  }
  return Tensor::borrow(e.dtype, e.shape, data, mapping_);
}

void write_safetensors_streamed(const std::filesystem::path& path, const std::vector<TensorSpec>& specs,
                                const std::map<std::string, std::string>& metadata,
                                const std::function<void(size_t index, std::vector<std::byte>& bytes)>& fill) {
  const std::string where = path.string();

  // ordered_json keeps the given key order, which is also the offset order.
  nlohmann::ordered_json root = nlohmann::ordered_json::object();
  if (!metadata.empty()) {
    auto& meta = root[std::string(kMetadataKey)] = nlohmann::ordered_json::object();
    for (const auto& [key, value] : metadata) meta[key] = value;
  }
  uint64_t offset = 0;
  std::set<std::string_view> names;
  std::vector<uint64_t> sizes;
  for (const TensorSpec& spec : specs) {
    const std::string what = cat(where, ": tensor ", in_quotes(spec.name));
    if (spec.name == kMetadataKey) fail(what, ": the name is reserved for metadata");
    if (!names.insert(spec.name).second) fail(what, ": duplicate tensor name");
    const uint64_t count = uint64_t(checked_numel(spec.shape, what));
    if (count > std::numeric_limits<uint64_t>::max() / dtype_size(spec.dtype)) fail(what, ": byte size overflows 64 bits");
    const uint64_t bytes = count * dtype_size(spec.dtype);
    nlohmann::ordered_json shape = nlohmann::ordered_json::array();
    for (int64_t d : spec.shape) shape.push_back(d);
    root[spec.name] = {{"dtype", std::string(dtype_name(spec.dtype))},
                       {"shape", std::move(shape)},
                       {"data_offsets", {offset, offset + bytes}}};
    offset += bytes;
    sizes.push_back(bytes);
  }
  std::string header;
  try {
    header = root.dump();  // strict error handler: throws on names or metadata that are not UTF-8
  } catch (const nlohmann::json::exception& e) {
    fail(where, ": cannot encode the header: ", e.what());
  }
  // Spaces after the JSON (the format's padding) so that the data starts 64 bytes into the file after the
  // length: with the mapping page-aligned, a tensor at a multiple of 64 bytes is cache-line aligned in memory.
  header.append((kDataAlignment - (sizeof(uint64_t) + header.size()) % kDataAlignment) % kDataAlignment, ' ');
  unsigned char length[8];
  for (int i = 0; i < 8; ++i) length[i] = static_cast<unsigned char>(uint64_t(header.size()) >> (8 * i));

  write_file_atomically(path, [&](AtomicFileSink& sink) {
    sink.write(length, sizeof length);
    sink.write(header);
    std::vector<std::byte> bytes;
    for (size_t i = 0; i < specs.size(); ++i) {
      bytes.assign(size_t(sizes[i]), std::byte{0});
      fill(i, bytes);
      if (bytes.size() != sizes[i]) fail(where, ": tensor ", in_quotes(specs[i].name), " was filled with the wrong size");
      if (!bytes.empty()) sink.write(bytes.data(), bytes.size());
    }
  });
}

void write_safetensors(const std::filesystem::path& path, const std::vector<std::pair<std::string, Tensor>>& tensors,
                       const std::map<std::string, std::string>& metadata) {
  std::vector<TensorSpec> specs;
  for (const auto& [name, t] : tensors) {
    if (!t.defined()) fail(path.string(), ": tensor ", in_quotes(name), ": tensor is undefined");
    specs.push_back({name, t.dtype(), t.shape()});
  }
  write_safetensors_streamed(path, specs, metadata, [&](size_t i, std::vector<std::byte>& bytes) {
    if (!bytes.empty()) std::memcpy(bytes.data(), tensors[i].second.data(), bytes.size());
  });
}

WeightStore WeightStore::open_file(const std::filesystem::path& path) {
  WeightStore store;
  store.files_.push_back(SafetensorsFile::open(path));
  for (const SafetensorsEntry& e : store.files_[0].entries()) store.where_.emplace(e.name, 0);
  return store;
}

WeightStore WeightStore::open_index(const std::filesystem::path& index_path) {
  const std::string where = index_path.string();
  std::ifstream in(index_path, std::ios::binary);
  if (!in) fail(where, ": cannot open index: ", errno_text(errno));
  const std::string text((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  if (in.bad()) fail(where, ": cannot read index");
  const json root = with_context(where, [&] { return parse_strict_json(text, "top-level key"); });
  if (!root.is_object()) fail(where, ": index is not a JSON object, got ", type_of(root));
  if (root.contains("metadata") && !root.at("metadata").is_object())
    fail(where, ": \"metadata\" must be an object, got ", type_of(root.at("metadata")));
  if (!root.contains("weight_map")) fail(where, ": missing field \"weight_map\"");
  const json& weight_map = root.at("weight_map");
  if (!weight_map.is_object()) fail(where, ": \"weight_map\" must be an object, got ", type_of(weight_map));

  const std::filesystem::path dir = index_path.parent_path().empty() ? "." : index_path.parent_path();
  std::error_code ec;
  const std::filesystem::path real_dir = std::filesystem::canonical(dir, ec);
  if (ec) fail(where, ": cannot resolve the index directory ", dir.string(), ": ", ec.message());

  WeightStore store;
  std::map<std::string, size_t> shard_index;  // shard file name -> index into files_
  std::map<std::string, std::string> listed;  // tensor name -> shard file name, as the index says
  for (const auto& [name, value] : weight_map.items()) {
    const std::string field = cat("weight_map[", in_quotes(name), "]");
    if (!value.is_string()) fail(where, ": ", field, " must be a shard file name string, got ", type_of(value));
    const std::string shard = value.get<std::string>();
    // Plain names only: the index must not reach files outside its own directory.
    if (shard.empty() || shard == "." || shard == ".." || shard.find('/') != std::string::npos ||
        shard.find('\0') != std::string::npos)
      fail(where, ": ", field, " = ", in_quotes(shard), " is not a plain file name in the index directory");
    listed.emplace(name, shard);
    if (shard_index.count(shard)) continue;

    const std::filesystem::path shard_path = dir / shard;
    const std::filesystem::path real = std::filesystem::canonical(shard_path, ec);
    if (ec) fail(where, ": shard ", in_quotes(shard), " named by ", field, " cannot be opened: ", ec.message());
    if (!path_is_within(real, real_dir))
      fail(where, ": shard ", in_quotes(shard), " resolves to ", real.string(), ", outside the index directory");
    shard_index.emplace(shard, store.files_.size());
    store.files_.push_back(with_context(where, [&] { return SafetensorsFile::open(shard_path); }));
  }

  for (const auto& [name, shard] : listed) {
    const SafetensorsFile& file = store.files_[shard_index.at(shard)];
    if (!file.contains(name))
      fail(where, ": tensor ", in_quotes(name), " is listed in shard ", in_quotes(shard),
           ", which does not contain it");
  }
  // Duplicates first, so a tensor held by two shards is reported as such whatever the shard order.
  std::map<std::string, std::string> holder;  // tensor name -> the shard holding it
  for (const auto& [shard, i] : shard_index) {
    for (const SafetensorsEntry& e : store.files_[i].entries()) {
      const auto [it, inserted] = holder.emplace(e.name, shard);
      if (!inserted)
        fail(where, ": tensor ", in_quotes(e.name), " is in two shards, ", in_quotes(it->second), " and ",
             in_quotes(shard));
    }
  }
  // Every listed tensor is in the shard the index names and in no other, so a listed tensor also points at
  // the shard that holds it; what remains is a shard tensor the index does not list.
  for (const auto& [name, shard] : holder) {
    if (!listed.count(name))
      fail(where, ": shard ", in_quotes(shard), " holds tensor ", in_quotes(name), ", which the index does not list");
    store.where_.emplace(name, shard_index.at(shard));
  }
  return store;
}

std::vector<std::string> WeightStore::names() const {
  std::vector<std::string> out;
  out.reserve(where_.size());
  for (const auto& [name, i] : where_) out.push_back(name);
  return out;
}

namespace {

[[noreturn]] void fail_missing(const std::vector<SafetensorsFile>& files, const std::string& name) {
  if (files.empty()) fail("no tensor named ", in_quotes(name), " (the weight store is empty)");
  if (files.size() == 1) fail(files[0].path().string(), ": no tensor named ", in_quotes(name));
  fail(files[0].path().parent_path().string(), ": no tensor named ", in_quotes(name), " in any of ", files.size(),
       " shards");
}

}  // namespace

const SafetensorsEntry& WeightStore::entry(const std::string& name) const {
  const auto it = where_.find(name);
  if (it == where_.end()) fail_missing(files_, name);
  return files_[it->second].entry(name);
}

Tensor WeightStore::tensor(const std::string& name) const {
  const auto it = where_.find(name);
  if (it == where_.end()) fail_missing(files_, name);
  return files_[it->second].tensor(name);
}

const std::filesystem::path& WeightStore::file_of(const std::string& name) const {
  const auto it = where_.find(name);
  if (it == where_.end()) fail_missing(files_, name);
  return files_[it->second].path();
}

}  // namespace wam
