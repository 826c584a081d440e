#include "importer/weight_check.h"

#include <cstring>
#include <string>

#include "base/error.h"
#include "importer/safetensors.h"

namespace wam {
namespace {

// NaN and Inf are the values whose exponent bits are all ones, in every IEEE format.
template <class Bits>
int64_t scan(const Tensor& t, Bits exponent, int64_t* bad_count) {
  const auto* bytes = static_cast<const unsigned char*>(t.data());
  const int64_t count = t.numel();
  int64_t first = -1;
  for (int64_t i = 0; i < count; ++i) {
    Bits bits;
    std::memcpy(&bits, bytes + size_t(i) * sizeof(Bits), sizeof(Bits));
    if ((bits & exponent) == exponent) {
      if (first < 0) first = i;
      if (!bad_count) return first;
      ++*bad_count;
    }
  }
  return first;
}

int64_t first_bad(const Tensor& t, int64_t* bad_count) {
  switch (t.dtype()) {
    case DType::F32: return scan<uint32_t>(t, 0x7f800000u, bad_count);
    case DType::F64: return scan<uint64_t>(t, 0x7ff0000000000000ull, bad_count);
    case DType::BF16: return scan<uint16_t>(t, uint16_t(0x7f80), bad_count);
    case DType::F16: return scan<uint16_t>(t, uint16_t(0x7c00), bad_count);
    default: return -1;
  }
}

double value_at(const Tensor& t, int64_t i) {
  const auto* bytes = static_cast<const unsigned char*>(t.data()) + size_t(i) * dtype_size(t.dtype());
  uint16_t half;
  std::memcpy(&half, bytes, 2);
  switch (t.dtype()) {
    case DType::F32: { float v; std::memcpy(&v, bytes, 4); return v; }
    case DType::F64: { double v; std::memcpy(&v, bytes, 8); return v; }
    case DType::BF16: return bf16_to_f32(half);
    case DType::F16: return f16_to_f32(half);
    default: return 0;
  }
}

Shape coordinates(const Shape& shape, int64_t index) {
  Shape at(shape.size());
  for (size_t d = shape.size(); d-- > 0;) {
    at[d] = index % shape[d];
    index /= shape[d];
  }
  return at;
}

}  // namespace

int64_t first_nonfinite(const Tensor& t) { return first_bad(t, nullptr); }

WeightCheck check_weights_finite(const std::vector<std::filesystem::path>& files) {
  WeightCheck check;
  std::vector<std::string> bad;
  for (const std::filesystem::path& path : files) {
    const SafetensorsFile file = SafetensorsFile::open(path);
    for (const SafetensorsEntry& e : file.entries()) {
      if (!dtype_is_float(e.dtype)) continue;
      const Tensor t = file.tensor(e.name);
      ++check.tensors;
      check.values += t.numel();
      int64_t count = 0;
      const int64_t first = first_bad(t, &count);
      if (first < 0) continue;
      const double value = value_at(t, first);
      bad.push_back(cat(path.string(), ": tensor '", e.name, "' (", dtype_name(e.dtype), shape_str(e.shape), "): ", value,
                        " at index ", first, " ", shape_str(coordinates(e.shape, first)), count > 1 ? cat(" and ", count - 1, " more") : ""));
    }
  }
  if (bad.empty()) return check;
  std::string message = cat("--check-weights: ", bad.size(), " of ", check.tensors, " weight tensors hold NaN or Inf:");
  for (size_t i = 0; i < bad.size() && i < 20; ++i) message += "\n  " + bad[i];
  if (bad.size() > 20) message += cat("\n  ... and ", bad.size() - 20, " more tensors");
  throw Error(message);
}

std::vector<std::filesystem::path> export_weight_files(const Export& ex) {
  std::vector<std::filesystem::path> files = ex.weight_files;
  if (std::filesystem::exists(ex.dir / "adapter")) files.push_back(ex.dir / "adapter" / "adapter_model.safetensors");
  if (ex.config.has_scheduler) files.push_back(ex.dir / "scheduler.safetensors");
  return files;
}

}  // namespace wam
