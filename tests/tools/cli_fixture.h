// The fixture of the tests that drive the real `wam` binary: a scratch directory, `wam ARGS...` captured, the
// one-line error check, and a tiny export and its bundle made on first use (cli_test, instruction_test).
#pragma once

#include <gtest/gtest.h>

#include <filesystem>
#include <string>
#include <vector>

#include "tests/test_util.h"
#include "tests/tools/run_wam.h"

namespace wam::testing {

class CliFixture : public ::testing::Test {
 protected:
  // Runs `wam ARGS...` (each argument quoted) with stdout and stderr captured.
  WamResult wam(const std::vector<std::string>& args) { return run_wam(args, tmp.path()); }

  // Exit 1, nothing on stdout, exactly one line on stderr starting "wam: error: " and containing `parts`.
  ::testing::AssertionResult fails_with(const std::vector<std::string>& args, const std::vector<std::string>& parts) {
    const WamResult r = wam(args);
    if (r.code != 1) return ::testing::AssertionFailure() << "expected exit 1\n" << r;
    if (!r.out.empty()) return ::testing::AssertionFailure() << "expected no stdout\n" << r;
    if (r.err.rfind("wam: error: ", 0) != 0) return ::testing::AssertionFailure() << "stderr does not start with 'wam: error: '\n" << r;
    if (r.err.find('\n') != r.err.size() - 1) return ::testing::AssertionFailure() << "stderr is not exactly one line\n" << r;
    for (const std::string& p : parts)
      if (r.err.find(p) == std::string::npos) return ::testing::AssertionFailure() << "stderr lacks '" << p << "'\n" << r;
    return ::testing::AssertionSuccess();
  }

  // A synthesized tiny export, made once per test.
  const std::filesystem::path& model() {
    if (model_.empty()) {
      model_ = tmp / "model";
      const WamResult r = wam({"synth", "--preset", "tiny", "-o", model_.string()});
      EXPECT_EQ(r.code, 0) << r;
      EXPECT_NE(r.out.find("wrote fastwam preset tiny to " + model_.string()), std::string::npos) << r;
    }
    return model_;
  }

  // The tiny export converted to a bundle, once per test.
  const std::filesystem::path& bundle() {
    if (bundle_.empty()) {
      bundle_ = tmp / "model.wamb";
      const WamResult r = wam({"convert", model().string(), "-o", bundle_.string()});
      EXPECT_EQ(r.code, 0) << r;
    }
    return bundle_;
  }

  TempDir tmp;
  std::filesystem::path model_, bundle_;
};

}  // namespace wam::testing
