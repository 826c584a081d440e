// `wam convert --check-weights`: every weight of an export (base files or shards, the adapter, the scheduler),
// in any float dtype (F32, F16, BF16, F64), scanned for NaN and Inf before anything is compiled from it. A
// non-finite weight would be folded into the bundle and turn every action it touches into NaN.
#pragma once

#include <cstdint>
#include <filesystem>
#include <vector>

#include "base/tensor.h"
#include "importer/export.h"

namespace wam {

// Index of the first NaN or Inf element of `t` (any float dtype, read bit by bit), or -1; -1 for integer
// dtypes, which cannot hold either.
int64_t first_nonfinite(const Tensor& t);

struct WeightCheck {
  int64_t tensors = 0;  // float tensors scanned
  int64_t values = 0;   // their elements
};

// Scans every tensor of `files`. Throws one wam::Error listing (up to 20) the tensors that hold a NaN or an
// Inf, each with its file, dtype and shape, the first bad flat index with its coordinates, the value there
// and how many bad values it holds.
WeightCheck check_weights_finite(const std::vector<std::filesystem::path>& files);

// The files of an imported export: its base weight files, adapter/adapter_model.safetensors and
// scheduler.safetensors.
std::vector<std::filesystem::path> export_weight_files(const Export& ex);

}  // namespace wam
