// Helpers shared by the tests: temporary directories and tolerance comparisons that report the worst element.
#pragma once

#include <gtest/gtest.h>

#include <cmath>
#include <filesystem>
#include <functional>
#include <string>
#include <vector>

#include "base/error.h"
#include "base/tensor.h"

namespace wam::testing {

// A fresh directory under the system temp dir, removed when the object goes away.
class TempDir {
 public:
  TempDir() {
    std::string pattern = (std::filesystem::temp_directory_path() / "wam-test-XXXXXX").string();
    if (!mkdtemp(pattern.data())) throw std::runtime_error("mkdtemp failed");
    path_ = pattern;
  }
  ~TempDir() {
    std::error_code ec;
    std::filesystem::remove_all(path_, ec);
  }
  TempDir(const TempDir&) = delete;
  TempDir& operator=(const TempDir&) = delete;
  const std::filesystem::path& path() const { return path_; }
  std::filesystem::path operator/(const std::string& name) const { return path_ / name; }

 private:
  std::filesystem::path path_;
};

// |a - b| <= atol + rtol |b| elementwise (b is the reference), the ONNX Runtime style used across the project.
inline ::testing::AssertionResult all_close(const std::vector<float>& a, const std::vector<float>& b, double atol, double rtol) {
  if (a.size() != b.size()) return ::testing::AssertionFailure() << "sizes differ: " << a.size() << " vs " << b.size();
  size_t worst = 0, bad = 0;
  double worst_excess = -1;
  for (size_t i = 0; i < a.size(); ++i) {
    const double diff = std::fabs(double(a[i]) - double(b[i]));
    const double limit = atol + rtol * std::fabs(double(b[i]));
    const bool ok = diff <= limit || (std::isnan(a[i]) && std::isnan(b[i]));
    if (!ok) ++bad;
    const double excess = std::isnan(diff) ? INFINITY : diff - limit;
    if (excess > worst_excess) worst_excess = excess, worst = i;
  }
  if (bad == 0) return ::testing::AssertionSuccess();
  return ::testing::AssertionFailure() << bad << " of " << a.size() << " elements out of tolerance; worst at " << worst
                                       << ": " << a[worst] << " vs " << b[worst] << " (atol " << atol << ", rtol " << rtol << ")";
}

inline ::testing::AssertionResult all_close(const Tensor& a, const Tensor& b, double atol, double rtol) {
  if (a.shape() != b.shape()) return ::testing::AssertionFailure() << "shapes differ: " << shape_str(a.shape()) << " vs " << shape_str(b.shape());
  return all_close(a.to_f32(), b.to_f32(), atol, rtol);
}

// Runs `body`, which must throw wam::Error whose message contains every one of `parts`.
inline ::testing::AssertionResult throws_with(const std::function<void()>& body, const std::vector<std::string>& parts) {
  try {
    body();
  } catch (const Error& e) {
    const std::string message = e.what();
    for (const std::string& p : parts)
      if (message.find(p) == std::string::npos)
        return ::testing::AssertionFailure() << "message '" << message << "' lacks '" << p << "'";
    return ::testing::AssertionSuccess();
  } catch (const std::exception& e) {
    return ::testing::AssertionFailure() << "threw a non-wam::Error: " << e.what();
  }
  return ::testing::AssertionFailure() << "did not throw";
}

// The fp32 tolerance of DESIGN.md.
constexpr double kAtol = 1e-5, kRtol = 1e-4;

}  // namespace wam::testing
