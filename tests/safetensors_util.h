// Helpers shared by the tests that rewrite a safetensors file (a bundle) in another form.
#pragma once

#include <filesystem>
#include <string>
#include <utility>
#include <vector>

#include "base/tensor.h"
#include "importer/safetensors.h"

namespace wam::testing {

// Every tensor of `file`, cloned out of its mapping, in the file's order.
inline std::vector<std::pair<std::string, Tensor>> all_tensors(const SafetensorsFile& file) {
  std::vector<std::pair<std::string, Tensor>> tensors;
  for (const auto& e : file.entries()) tensors.emplace_back(e.name, file.tensor(e.name).clone());
  return tensors;
}

// Copies `from` to `to` with a 4-byte tensor ahead of all the others (same metadata): every tensor then sits
// 4 bytes past where the writer puts it, the layout of bundles written before their packed weights were aligned.
inline void write_misaligned_copy(const std::filesystem::path& from, const std::filesystem::path& to) {
  const SafetensorsFile file = SafetensorsFile::open(from);
  std::vector<std::pair<std::string, Tensor>> tensors = {{"older_layout", Tensor::zeros(DType::U8, {4})}};
  for (auto& t : all_tensors(file)) tensors.push_back(std::move(t));
  write_safetensors(to, tensors, file.metadata());
}

}  // namespace wam::testing
