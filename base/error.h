// The one error type of the engine. Every failure a user can cause (a bad file, a bad field, a bad input
// tensor) is thrown as wam::Error with a message that names the file, the tensor or the field; the CLI and the
// C ABI turn it into a non-zero exit or a status code. Nothing user-triggerable uses assert().
#pragma once

#include <sstream>
#include <stdexcept>
#include <string>
#include <utility>

#include "wam/error.h"  // the class itself: public, the embedding API throws it

namespace wam {


// Concatenates anything streamable into one string: cat("tensor ", name, ": shape ", 3).
template <class... Args>
std::string cat(Args&&... args) {
  std::ostringstream out;
  (out << ... << std::forward<Args>(args));
  return out.str();
}

template <class... Args>
[[noreturn]] void fail(Args&&... args) {
  throw Error(cat(std::forward<Args>(args)...));
}

// Re-throws an Error with `context` in front ("config.json: " + message), keeping the one error type.
template <class F>
auto with_context(const std::string& context, F&& body) -> decltype(body()) {
  try {
    return body();
  } catch (const Error& e) {
    throw Error(context + ": " + e.what());
  }
}

}  // namespace wam
