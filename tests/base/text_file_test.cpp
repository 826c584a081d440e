// read_text_file (base/text_file.h): the bytes as they are, and the file named when it cannot be read.
#include "base/text_file.h"

#include <gtest/gtest.h>

#include <fstream>

#include "tests/test_util.h"

namespace wam {
namespace {

TEST(TextFile, ReadsEveryByte) {
  testing::TempDir tmp;
  const std::string bytes = std::string("{\"a\": 1}\n\0\r\n", 12) + std::string(100000, 'x');
  std::ofstream(tmp / "f.json", std::ios::binary) << bytes;
  EXPECT_EQ(read_text_file(tmp / "f.json"), bytes);
  std::ofstream(tmp / "empty.json", std::ios::binary).flush();
  EXPECT_EQ(read_text_file(tmp / "empty.json"), "");
}

TEST(TextFile, NamesAFileItCannotOpen) {
  testing::TempDir tmp;
  EXPECT_TRUE(testing::throws_with([&] { read_text_file(tmp / "absent.json"); }, {"absent.json", "cannot open"}));
}

}  // namespace
}  // namespace wam
