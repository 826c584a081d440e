// `wam convert` killed part way (SIGINT, SIGKILL): nothing partial appears at the destination, no temporary is
// left beside it, and a bundle that was there before is byte for byte intact and still loads. The bundle is
// written unnamed (O_TMPFILE) and renamed into place when complete (importer/safetensors.h), so the test
// waits until the process holds that unnamed file open (/proc/PID/fd), which is while the bytes are being
// written, and kills it then. The `small` preset makes the write long enough to be caught.
#include <gtest/gtest.h>
#include <fcntl.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <chrono>
#include <fstream>
#include <iostream>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include "importer/synth.h"
#include "runtime/bundle.h"
#include "tests/test_util.h"
#include "tests/tools/run_wam.h"

namespace wam {
namespace {

namespace fs = std::filesystem;

std::set<std::string> entries(const fs::path& dir) {
  std::set<std::string> names;
  for (const auto& e : fs::directory_iterator(dir)) names.insert(e.path().filename().string());
  return names;
}

// Whether process `pid` holds open a file being written in `dir`: an O_TMPFILE file shows as "DIR/#N (deleted)".
bool writing_in(pid_t pid, const fs::path& dir) {
  std::error_code ec;
  const std::string prefix = fs::canonical(dir).string() + "/";
  for (const auto& fd : fs::directory_iterator(cat("/proc/", pid, "/fd"), ec)) {
    const fs::path target = fs::read_symlink(fd.path(), ec);
    if (ec) continue;
    const std::string t = target.string();
    if (t.rfind(prefix, 0) == 0 && (t.compare(prefix.size(), 1, "#") == 0 || t.find(".tmp-") != std::string::npos)) return true;
  }
  return false;
}

class InterruptedConvert : public ::testing::Test {
 protected:
  static void SetUpTestSuite() {
    exports_ = new testing::TempDir;
    synthesize_export(*exports_ / "small", SynthOptions{.preset = "small"});
    synthesize_export(*exports_ / "tiny", SynthOptions{});
  }
  static void TearDownTestSuite() {
    delete exports_;
    exports_ = nullptr;
  }
  static fs::path small() { return *exports_ / "small"; }

  fs::path out_dir() const { return tmp / "out"; }
  fs::path bundle() const { return out_dir() / "model.wamb"; }

  // Puts a bundle at the destination (from the tiny export) and keeps its bytes.
  void write_previous_bundle() {
    convert_export(*exports_ / "tiny", bundle(), {});
    previous_ = testing::read_text_file(bundle());
  }

  // After an interrupted convert over write_previous_bundle()'s: that bundle is alone at the destination, byte
  // for byte, and loads.
  void expect_previous_bundle_kept() {
    EXPECT_EQ(entries(out_dir()), std::set<std::string>{"model.wamb"});
    EXPECT_TRUE(testing::read_text_file(bundle()) == previous_) << "the previous bundle changed";
    EXPECT_EQ(Bundle::open(bundle()).config().action.hidden_dim, 32) << "the tiny bundle no longer loads";
  }

  // interrupt()'s `ready`: the convert has started writing into out_dir().
  auto while_writing() {
    return [this](pid_t pid, const fs::path&) { return is_writing(pid, out_dir()); };
  }

  // Converts `small` to bundle() (with --force) and sends `sig` once `ready` says so. Retried, with the
  // destination as it was, when the convert finished before it could be caught; fails if it always did.
  template <class Ready>
  ::testing::AssertionResult interrupt(int sig, Ready ready) {
    for (int attempt = 0; attempt < 5; ++attempt) {
      const fs::path err = tmp / "stderr.txt";
      const pid_t pid = testing::spawn_wam({"convert", small().string(), "-o", bundle().string(), "--force"}, err);
      int status = 0;
      bool sent = false;
      const auto deadline = std::chrono::steady_clock::now() + std::chrono::minutes(5);
      while (::waitpid(pid, &status, WNOHANG) == 0) {
        if (!sent && ready(pid, err)) {
          ::kill(pid, sig);
          sent = true;
        }
        if (std::chrono::steady_clock::now() > deadline) {
          ::kill(pid, SIGKILL);
          ::waitpid(pid, &status, 0);
          return ::testing::AssertionFailure() << "convert did not finish in 5 minutes";
        }
        std::this_thread::sleep_for(std::chrono::microseconds(200));
      }
      if (!sent) {
        std::cerr << "convert finished before it was caught; again\n";
        std::error_code ec;
        fs::remove(bundle(), ec);
        if (!previous_.empty()) std::ofstream(bundle(), std::ios::binary) << previous_;
        continue;
      }
      if (!WIFSIGNALED(status) || WTERMSIG(status) != sig)
        return ::testing::AssertionFailure() << "convert was not ended by signal " << sig << " (status " << status << ")\n"
                                             << testing::read_text_file(err);
      return ::testing::AssertionSuccess();
    }
    return ::testing::AssertionFailure() << "convert finished every time before it could be interrupted";
  }

  static bool is_writing(pid_t pid, const fs::path& dir) { return writing_in(pid, dir); }

  testing::TempDir tmp;
  std::string previous_;  // the destination's bytes before the convert, if it had any
  static testing::TempDir* exports_;
};

testing::TempDir* InterruptedConvert::exports_ = nullptr;

TEST_F(InterruptedConvert, SigkillWhileWritingLeavesNothing) {
  fs::create_directory(out_dir());
  ASSERT_TRUE(interrupt(SIGKILL, while_writing()));
  EXPECT_TRUE(entries(out_dir()).empty()) << *entries(out_dir()).begin();
}

TEST_F(InterruptedConvert, SigintWhileWritingLeavesNothing) {
  fs::create_directory(out_dir());
  ASSERT_TRUE(interrupt(SIGINT, while_writing()));
  EXPECT_TRUE(entries(out_dir()).empty()) << *entries(out_dir()).begin();
}

TEST_F(InterruptedConvert, SigkillWhileWritingKeepsThePreviousBundle) {
  fs::create_directory(out_dir());
  write_previous_bundle();
  ASSERT_TRUE(interrupt(SIGKILL, while_writing()));
  expect_previous_bundle_kept();
}

TEST_F(InterruptedConvert, SigintWhileWritingKeepsThePreviousBundle) {
  fs::create_directory(out_dir());
  write_previous_bundle();
  ASSERT_TRUE(interrupt(SIGINT, while_writing()));
  expect_previous_bundle_kept();
}

TEST_F(InterruptedConvert, SigintWhileCompilingKeepsThePreviousBundle) {
  fs::create_directory(out_dir());
  write_previous_bundle();
  ASSERT_TRUE(interrupt(SIGINT, [&](pid_t, const fs::path& err) {
    return fs::exists(err) && testing::read_text_file(err).find("compiling:") != std::string::npos;  // before the child opens it: not yet
  }));
  expect_previous_bundle_kept();
}

}  // namespace
}  // namespace wam
