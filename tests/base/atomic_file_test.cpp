// base/atomic_file: a file appears whole or not at all, and a failed write leaves what was there.
#include "base/atomic_file.h"

#include <gtest/gtest.h>

#include <filesystem>
#include <fstream>
#include <sstream>
#include <string>

#include "tests/test_util.h"

namespace wam {
namespace {

namespace fs = std::filesystem;

std::string read(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  std::ostringstream out;
  out << in.rdbuf();
  return out.str();
}

size_t entries(const fs::path& dir) {
  size_t n = 0;
  for ([[maybe_unused]] const auto& e : fs::directory_iterator(dir)) ++n;
  return n;
}

TEST(AtomicFile, WritesAndReplacesWholeFiles) {
  testing::TempDir tmp;
  const fs::path file = tmp / "out.json";
  write_file_atomically(file, "first");
  EXPECT_EQ(read(file), "first");
  write_file_atomically(file, [](AtomicFileSink& sink) {
    sink.write("sec");
    sink.write(std::string(1 << 20, 'x'));  // more than one write call's worth
  });
  EXPECT_EQ(read(file), "sec" + std::string(1 << 20, 'x'));
  EXPECT_EQ(entries(tmp.path()), 1u) << "no temporary is left beside the file";
}

TEST(AtomicFile, AFailedWriteKeepsThePreviousFileAndLeavesNoTemporary) {
  testing::TempDir tmp;
  const fs::path file = tmp / "model.wamb";
  write_file_atomically(file, "previous");
  EXPECT_THROW(write_file_atomically(file,
                                     [](AtomicFileSink& sink) {
                                       sink.write("half of the new");
                                       fail("interrupted");
                                     }),
               Error);
  EXPECT_EQ(read(file), "previous");
  EXPECT_EQ(entries(tmp.path()), 1u);
}

TEST(AtomicFile, ErrorsNameTheDestination) {
  testing::TempDir tmp;
  const fs::path missing_dir = tmp / "no-such-dir" / "out.png";
  try {
    write_file_atomically(missing_dir, "x");
    FAIL() << "wrote into a missing directory";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find(missing_dir.string()), std::string::npos) << e.what();
  }
  // A directory where the file should go is not replaced.
  fs::create_directory(tmp / "taken");
  EXPECT_THROW(write_file_atomically(tmp / "taken", "x"), Error);
  EXPECT_TRUE(fs::is_directory(tmp / "taken"));
  EXPECT_EQ(entries(tmp.path()), 1u) << "nothing but the directory";
}

}  // namespace
}  // namespace wam
