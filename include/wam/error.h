// wam::Error: the one exception the engine throws for anything a caller can cause (a bad file, field, tensor
// or option). Its message names the file, the tensor or the field.
#pragma once

#include <stdexcept>
#include <string>

namespace wam {

class Error : public std::runtime_error {
 public:
  explicit Error(const std::string& message) : std::runtime_error(message) {}
};

}  // namespace wam
