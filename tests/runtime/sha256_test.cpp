// SHA-256 (runtime/sha256.h): published vectors, and a file's digest equal to that of its bytes across the
// reader's 4 MiB pieces.
#include "runtime/sha256.h"

#include <gtest/gtest.h>

#include <fstream>
#include <string>

#include "base/error.h"
#include "tests/test_util.h"

namespace wam {
namespace {

using testing::throws_with;

// FIPS 180-2 appendix B and the NIST examples, plus a UTF-8 string and the upstream prompt of one instruction
// (hashlib.sha256(s.encode("utf-8")).hexdigest(), computed outside this project).
TEST(Sha256, KnownVectors) {
  EXPECT_EQ(sha256_hex(""), "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
  EXPECT_EQ(sha256_hex("abc"), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
  EXPECT_EQ(sha256_hex("abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq"),
            "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1");
  EXPECT_EQ(sha256_hex(std::string(1000000, 'a')), "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0");
  EXPECT_EQ(sha256_hex("gr\xc3\xbcner W\xc3\xbcrfel \xe2\x86\x92 Korb"),  // "grüner Würfel → Korb"
            "bd175b8f4b09ddd1f1e07b48f4243ca526f8dc300a198b8ddd25a66a4601e3df");
  EXPECT_EQ(sha256_hex("A video recorded from a robot's point of view executing the following instruction: put the red "
                       "block in the basket"),
            "0fe47dedbe7415e1a8c348441824555f22ceef8ea915d5e360c2f19adb76df61");
}

TEST(Sha256, FileEqualsItsBytes) {
  testing::TempDir tmp;
  for (size_t size : {size_t(0), size_t(1), size_t(4) << 20, (size_t(4) << 20) + 1, size_t(9) << 20}) {
    std::string bytes(size, '\0');
    for (size_t i = 0; i < size; ++i) bytes[i] = char((i * 2654435761u) >> 13);
    const auto path = tmp / cat("f", size);  // not "f" + to_string: GCC 12 flags that with a false -Wrestrict
    std::ofstream(path, std::ios::binary).write(bytes.data(), std::streamsize(bytes.size()));
    EXPECT_EQ(sha256_file_hex(path), sha256_hex(bytes)) << size;
  }
  EXPECT_EQ(sha256_file_hex(tmp / "f0"), "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855");
}

TEST(Sha256, MissingFileIsNamed) {
  testing::TempDir tmp;
  EXPECT_TRUE(throws_with([&] { sha256_file_hex(tmp / "absent.wamb"); }, {"absent.wamb", "cannot open"}));
}

}  // namespace
}  // namespace wam
