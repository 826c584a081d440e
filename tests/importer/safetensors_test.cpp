#include "importer/safetensors.h"

#include <gmock/gmock.h>
#include <gtest/gtest.h>
#include <unistd.h>

#include <cctype>
#include <cstdint>
#include <cstring>
#include <fstream>
#include <iterator>
#include <limits>
#include <sstream>
#include <string>
#include <vector>

#include "base/error.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using testing::AllOf;
using testing::HasSubstr;
using testing::StartsWith;

// The 8-byte little-endian length prefix, built by hand so tests do not depend on the writer.
std::string le64(uint64_t value) {
  std::string out(8, '\0');
  for (int i = 0; i < 8; ++i) out[size_t(i)] = char((value >> (8 * i)) & 0xff);
  return out;
}

std::string read_bytes(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
}

// A tensor entry as header JSON text, e.g. entry("F32", "[2]", 0, 8).
std::string entry(const std::string& dtype, const std::string& shape, uint64_t begin, uint64_t end) {
  return "{\"dtype\":\"" + dtype + "\",\"shape\":" + shape + ",\"data_offsets\":[" + std::to_string(begin) + "," +
         std::to_string(end) + "]}";
}

class SafetensorsTest : public testing::Test {
 protected:
  void SetUp() override {
    const auto* info = testing::UnitTest::GetInstance()->current_test_info();
    dir_ = fs::temp_directory_path() /
           ("wam_st_" + std::to_string(::getpid()) + "_" + info->test_suite_name() + "_" + info->name());
    fs::remove_all(dir_);
    fs::create_directories(dir_);
  }
  void TearDown() override { fs::remove_all(dir_); }

  fs::path write_raw(const std::string& name, const std::string& bytes) {
    const fs::path path = dir_ / name;
    std::ofstream out(path, std::ios::binary);
    out.write(bytes.data(), std::streamsize(bytes.size()));
    return path;
  }

  // A safetensors file assembled by hand: the header's length, the header bytes, the data bytes. Files with a
  // lying length prefix go through write_raw.
  fs::path write_file(const std::string& name, const std::string& header, const std::string& data = "") {
    return write_raw(name, le64(header.size()) + header + data);
  }

  // The message of the Error that opening `path` throws; fails the test if it opens.
  static std::string open_error(const fs::path& path) {
    try {
      SafetensorsFile::open(path);
    } catch (const Error& e) {
      return e.what();
    }
    ADD_FAILURE() << path << " opened but should have been rejected";
    return "";
  }

  static std::string index_error(const fs::path& path) {
    try {
      WeightStore::open_index(path);
    } catch (const Error& e) {
      return e.what();
    }
    ADD_FAILURE() << path << " opened but should have been rejected";
    return "";
  }

  fs::path dir_;
};

// Every rejection names the file first, then says what is wrong.
#define EXPECT_REJECTED(path, ...) EXPECT_THAT(open_error(path), AllOf(StartsWith((path).string() + ": "), __VA_ARGS__))

// --- framing ---------------------------------------------------------------------------------------------

TEST_F(SafetensorsTest, RejectsFilesShorterThanTheLengthPrefix) {
  for (size_t size = 0; size < 8; ++size) {
    const fs::path path = write_raw("short" + std::to_string(size), std::string(size, '\0'));
    EXPECT_REJECTED(path, HasSubstr(std::to_string(size) + " bytes, shorter than the 8-byte header length"));
  }
}

TEST_F(SafetensorsTest, RejectsMaximalHeaderLengthWithoutOverflow) {
  const fs::path path = write_raw("huge.safetensors", le64(std::numeric_limits<uint64_t>::max()) + "{}");
  EXPECT_REJECTED(path, HasSubstr("header length 18446744073709551615 exceeds the limit of 100000000 bytes"));
}

TEST_F(SafetensorsTest, RejectsHeaderLengthJustOverTheCap) {
  const fs::path path = write_raw("cap.safetensors", le64(100'000'001) + "{}");
  EXPECT_REJECTED(path, HasSubstr("exceeds the limit of 100000000 bytes"));
}

TEST_F(SafetensorsTest, RejectsHeaderLengthBeyondTheFile) {
  const fs::path path = write_raw("long.safetensors", le64(100) + "{}" + std::string(10, ' '));
  EXPECT_REJECTED(path, HasSubstr("header length 100 exceeds the 12 bytes that follow the length field"));
}

TEST_F(SafetensorsTest, RejectsEmptyHeader) {
  EXPECT_REJECTED(write_file("empty.safetensors", ""), HasSubstr("header: not valid JSON"));
}

// --- header text -----------------------------------------------------------------------------------------

TEST_F(SafetensorsTest, RejectsInvalidUtf8) {
  EXPECT_REJECTED(write_file("ff.safetensors", "{\"a\xff\":" + entry("F32", "[]", 0, 4) + "}", "abcd"),
                  HasSubstr("header is not valid UTF-8 (byte 0xff at header offset 3)"));
  // An overlong encoding of '/' and a UTF-16 surrogate are both ill-formed UTF-8.
  EXPECT_REJECTED(write_file("overlong.safetensors", "{\"\xc0\xaf\":" + entry("F32", "[]", 0, 4) + "}", "abcd"),
                  HasSubstr("not valid UTF-8 (byte 0xc0 at header offset 2)"));
  EXPECT_REJECTED(write_file("surrogate.safetensors", "{\"\xed\xa0\x80\":" + entry("U8", "[]", 0, 1) + "}", "a"),
                  HasSubstr("not valid UTF-8 (byte 0xed"));
  // Outside any string too, e.g. in the padding.
  EXPECT_REJECTED(write_file("pad.safetensors", "{}  \x80 "),
                  HasSubstr("not valid UTF-8 (byte 0x80 at header offset 4)"));
}

TEST_F(SafetensorsTest, AcceptsValidMultibyteUtf8Names) {
  const std::string name = "caf\xc3\xa9_\xe2\x82\xac_\xf0\x9f\x98\x80";  // é, €, 😀
  const SafetensorsFile file =
      SafetensorsFile::open(write_file("utf8.safetensors", "{\"" + name + "\":" + entry("U8", "[1]", 0, 1) + "}", "x"));
  EXPECT_TRUE(file.contains(name));
}

TEST_F(SafetensorsTest, RejectsInvalidJson) {
  EXPECT_REJECTED(write_file("cut.safetensors", "{\"a\":"), HasSubstr("header: not valid JSON"));
  EXPECT_REJECTED(write_file("garbage.safetensors", "{} x"), HasSubstr("header: not valid JSON"));
  EXPECT_REJECTED(write_file("comment.safetensors", "{/* c */}"), HasSubstr("header: not valid JSON"));
}

TEST_F(SafetensorsTest, RejectsHeaderThatIsNotAnObject) {
  EXPECT_REJECTED(write_file("array.safetensors", "[1, 2]  "), HasSubstr("header is not a JSON object, got array"));
  EXPECT_REJECTED(write_file("number.safetensors", "12"), HasSubstr("header is not a JSON object, got number"));
}

TEST_F(SafetensorsTest, RejectsWhitespaceOtherThanTrailingSpaces) {
  EXPECT_REJECTED(write_file("newline.safetensors", "{}\n"), HasSubstr("bytes other than space padding"));
  EXPECT_REJECTED(write_file("tab.safetensors", "{} \t "), HasSubstr("bytes other than space padding"));
  EXPECT_REJECTED(write_file("leading.safetensors", " {}"), HasSubstr("bytes other than space padding"));
}

TEST_F(SafetensorsTest, RejectsNonStringMetadataValue) {
  EXPECT_REJECTED(write_file("meta.safetensors", R"({"__metadata__":{"ok":"x","n":1}})"),
                  HasSubstr(R"(__metadata__["n"] must be a string, got number)"));
}

TEST_F(SafetensorsTest, RejectsMetadataThatIsNotAnObject) {
  EXPECT_REJECTED(write_file("meta.safetensors", R"({"__metadata__":"x"})"),
                  HasSubstr("__metadata__ must be an object of strings, got string"));
}

TEST_F(SafetensorsTest, ReadsMetadata) {
  const SafetensorsFile file = SafetensorsFile::open(write_file(
      "meta.safetensors", R"({"__metadata__":{"format":"pt","b":""},"x":)" + entry("U8", "[2]", 0, 2) + "}", "ab"));
  const std::map<std::string, std::string> expected = {{"format", "pt"}, {"b", ""}};
  EXPECT_EQ(file.metadata(), expected);
}

// --- tensor entries --------------------------------------------------------------------------------------

TEST_F(SafetensorsTest, RejectsUnknownDtype) {
  EXPECT_REJECTED(write_file("dtype.safetensors", "{\"w\":" + entry("F8_E4M3", "[1]", 0, 1) + "}", "x"),
                  HasSubstr(R"(tensor "w": unknown dtype "F8_E4M3")"));
  EXPECT_REJECTED(write_file("lower.safetensors", "{\"w\":" + entry("f32", "[1]", 0, 4) + "}", "xxxx"),
                  HasSubstr(R"(tensor "w": unknown dtype "f32")"));
}

TEST_F(SafetensorsTest, RejectsNonStringDtype) {
  EXPECT_REJECTED(write_file("dtype.safetensors", R"({"w":{"dtype":1,"shape":[],"data_offsets":[0,4]}})", "xxxx"),
                  HasSubstr(R"(tensor "w": dtype must be a string, got number)"));
}

TEST_F(SafetensorsTest, RejectsNegativeDimension) {
  EXPECT_REJECTED(write_file("neg.safetensors", "{\"w\":" + entry("F32", "[2, -1]", 0, 0) + "}"),
                  HasSubstr(R"(tensor "w": negative dimension -1 at shape[1])"));
}

TEST_F(SafetensorsTest, RejectsNonIntegerAndOutOfRangeDimensions) {
  EXPECT_REJECTED(write_file("frac.safetensors", "{\"w\":" + entry("F32", "[1.5]", 0, 4) + "}", "xxxx"),
                  HasSubstr(R"(tensor "w": shape[0] must be a non-negative integer, got 1.5)"));
  EXPECT_REJECTED(write_file("str.safetensors", "{\"w\":" + entry("F32", "[\"2\"]", 0, 8) + "}", "xxxxxxxx"),
                  HasSubstr(R"(tensor "w": shape[0] must be a non-negative integer)"));
  EXPECT_REJECTED(write_file("big.safetensors", "{\"w\":" + entry("U8", "[9223372036854775808]", 0, 0) + "}"),
                  HasSubstr(R"(tensor "w": shape[0] = 9223372036854775808 does not fit in int64)"));
  EXPECT_REJECTED(write_file("huge.safetensors", "{\"w\":" + entry("U8", "[18446744073709551616]", 0, 0) + "}"),
                  HasSubstr(R"(tensor "w": shape[0] must be a non-negative integer)"));
  EXPECT_REJECTED(write_file("shape.safetensors", "{\"w\":" + entry("U8", "3", 0, 3) + "}", "xxx"),
                  HasSubstr(R"(tensor "w": shape must be an array, got number)"));
}

TEST_F(SafetensorsTest, RejectsShapesWhoseSizeOverflows) {
  // [2^62, 8]: the element count itself passes 2^63.
  EXPECT_REJECTED(write_file("count.safetensors", "{\"w\":" + entry("F32", "[4611686018427387904, 8]", 0, 0) + "}"),
                  AllOf(HasSubstr(R"(tensor "w")"), HasSubstr("overflows 64 bits")));
  // [2^62] F32: the count fits, but 2^62 * 4 bytes = 2^64 does not.
  EXPECT_REJECTED(write_file("bytes.safetensors", "{\"w\":" + entry("F32", "[4611686018427387904]", 0, 0) + "}"),
                  HasSubstr(R"(tensor "w": byte size of F32 shape [4611686018427387904] overflows 64 bits)"));
}

TEST_F(SafetensorsTest, RejectsOverlappingOffsets) {
  const std::string header = "{\"a\":" + entry("F32", "[2]", 0, 8) + ",\"b\":" + entry("F32", "[2]", 4, 12) + "}";
  EXPECT_REJECTED(write_file("overlap.safetensors", header, std::string(12, 'x')),
                  HasSubstr(R"(tensor "b" [4, 12) overlaps tensor "a" [0, 8))"));
}

TEST_F(SafetensorsTest, RejectsIdenticalRanges) {
  const std::string header = "{\"a\":" + entry("F32", "[2]", 0, 8) + ",\"b\":" + entry("F32", "[2]", 0, 8) + "}";
  EXPECT_REJECTED(write_file("same.safetensors", header, std::string(8, 'x')),
                  HasSubstr(R"(tensor "b" [0, 8) overlaps tensor "a" [0, 8))"));
}

TEST_F(SafetensorsTest, RejectsGappedOffsets) {
  const std::string header = "{\"a\":" + entry("F32", "[2]", 0, 8) + ",\"b\":" + entry("F32", "[2]", 12, 20) + "}";
  EXPECT_REJECTED(write_file("gap.safetensors", header, std::string(20, 'x')),
                  HasSubstr(R"(gap of 4 bytes between tensor "a" (ends at 8) and tensor "b" (begins at 12))"));
}

TEST_F(SafetensorsTest, RejectsFirstTensorNotAtZero) {
  EXPECT_REJECTED(write_file("first.safetensors", "{\"a\":" + entry("F32", "[2]", 4, 12) + "}", std::string(12, 'x')),
                  HasSubstr(R"(first tensor "a" (in offset order) begins at 4, not 0)"));
}

TEST_F(SafetensorsTest, AcceptsUnsortedKeysThatAreContiguousInOffsetOrder) {
  const std::string header = "{\"b\":" + entry("U8", "[2]", 4, 6) + ",\"a\":" + entry("U8", "[4]", 0, 4) + "}";
  const SafetensorsFile file = SafetensorsFile::open(write_file("unsorted.safetensors", header, "aaaabb"));
  ASSERT_EQ(file.entries().size(), 2u);
  EXPECT_EQ(file.entries()[0].name, "a");  // entries() is in offset order
  EXPECT_EQ(file.entries()[1].name, "b");
  const Tensor b = file.tensor("b");
  EXPECT_EQ(std::string(b.data_as<char>(), 2), "bb");
}

TEST_F(SafetensorsTest, RejectsSizeMismatch) {
  EXPECT_REJECTED(write_file("size.safetensors", "{\"w\":" + entry("F32", "[3]", 0, 8) + "}", std::string(8, 'x')),
                  HasSubstr(R"(tensor "w": data_offsets [0, 8] span 8 bytes, but F32 [3] needs 12)"));
}

TEST_F(SafetensorsTest, RejectsTrailingBytes) {
  EXPECT_REJECTED(write_file("trail.safetensors", "{\"w\":" + entry("U8", "[2]", 0, 2) + "}", "abc"),
                  HasSubstr("1 trailing bytes after the tensor data (data section is 3 bytes, tensors cover 2)"));
  EXPECT_REJECTED(write_file("trail_empty.safetensors", "{}", "z"), HasSubstr("1 trailing bytes"));
}

TEST_F(SafetensorsTest, RejectsTruncatedData) {
  EXPECT_REJECTED(
      write_file("cut.safetensors", "{\"w\":" + entry("F32", "[2]", 0, 8) + "}", "abcd"),
      HasSubstr(R"(truncated data: tensor "w" ends at data offset 8 but the data section holds only 4 bytes)"));
}

TEST_F(SafetensorsTest, RejectsDuplicateTensorNames) {
  const std::string header = "{\"a\":" + entry("U8", "[1]", 0, 1) + ",\"a\":" + entry("U8", "[1]", 1, 2) + "}";
  EXPECT_REJECTED(write_file("dup.safetensors", header, "xy"), HasSubstr(R"(duplicate tensor name "a")"));
}

TEST_F(SafetensorsTest, RejectsDuplicateKeysInsideAnEntry) {
  EXPECT_REJECTED(
      write_file("dupkey.safetensors", R"({"w":{"dtype":"F32","dtype":"U8","shape":[1],"data_offsets":[0,1]}})", "x"),
      HasSubstr(R"(duplicate key "dtype" in object "w")"));
}

TEST_F(SafetensorsTest, RejectsDuplicateMetadataKeys) {
  EXPECT_REJECTED(write_file("dupmeta.safetensors", R"({"__metadata__":{"k":"1","k":"2"}})"),
                  HasSubstr(R"(duplicate key "k" in object "__metadata__")"));
}

TEST_F(SafetensorsTest, RejectsExtraFieldInEntry) {
  EXPECT_REJECTED(
      write_file("extra.safetensors", R"({"w":{"dtype":"U8","shape":[1],"data_offsets":[0,1],"extra":0}})", "x"),
      HasSubstr(R"(tensor "w": unknown field "extra")"));
}

TEST_F(SafetensorsTest, RejectsMissingFieldAndNonObjectEntry) {
  EXPECT_REJECTED(write_file("missing.safetensors", R"({"w":{"dtype":"U8","data_offsets":[0,1]}})", "x"),
                  HasSubstr(R"(tensor "w": missing field "shape")"));
  EXPECT_REJECTED(write_file("notobj.safetensors", R"({"w":[1]})"),
                  HasSubstr(R"(tensor "w": entry must be an object, got array)"));
}

TEST_F(SafetensorsTest, RejectsBadDataOffsets) {
  auto header = [](const std::string& offsets) {
    return R"({"w":{"dtype":"U8","shape":[1],"data_offsets":)" + offsets + "}}";
  };
  EXPECT_REJECTED(
      write_file("one.safetensors", header("[0]"), "x"),
      HasSubstr(R"(tensor "w": data_offsets must be an array of exactly 2 integers [BEGIN, END], got [0])"));
  EXPECT_REJECTED(write_file("three.safetensors", header("[0,1,2]"), "x"), HasSubstr("exactly 2 integers"));
  EXPECT_REJECTED(write_file("obj.safetensors", header(R"({"a":0,"b":1})"), "x"), HasSubstr("exactly 2 integers"));
  EXPECT_REJECTED(write_file("neg.safetensors", header("[-1,0]"), "x"),
                  HasSubstr(R"(tensor "w": data_offsets[0] must be a non-negative integer, got -1)"));
  EXPECT_REJECTED(write_file("frac.safetensors", header("[0,1.0]"), "x"),
                  HasSubstr(R"(tensor "w": data_offsets[1] must be a non-negative integer, got 1.0)"));
  EXPECT_REJECTED(write_file("reversed.safetensors", header("[1,0]"), "x"),
                  HasSubstr(R"(tensor "w": data_offsets BEGIN 1 is greater than END 0)"));
}

// --- accepted shapes -------------------------------------------------------------------------------------

TEST_F(SafetensorsTest, AcceptsRankZeroTensor) {
  const float value = 2.5f;
  const std::string data(reinterpret_cast<const char*>(&value), 4);
  const SafetensorsFile file =
      SafetensorsFile::open(write_file("scalar.safetensors", "{\"s\":" + entry("F32", "[]", 0, 4) + "}", data));
  const Tensor t = file.tensor("s");
  EXPECT_EQ(t.rank(), 0);
  EXPECT_EQ(t.numel(), 1);
  EXPECT_EQ(t.to_f32(), std::vector<float>{2.5f});
}

TEST_F(SafetensorsTest, AcceptsZeroSizeTensors) {
  // Zero-size tensors at the start, in the middle (sharing an offset with a full one) and at the end.
  const std::string header = "{\"z0\":" + entry("F32", "[0, 3]", 0, 0) + ",\"a\":" + entry("U8", "[2]", 0, 2) +
                             ",\"z1\":" + entry("I64", "[4, 0]", 2, 2) + ",\"b\":" + entry("U8", "[1]", 2, 3) +
                             ",\"z2\":" + entry("BF16", "[0]", 3, 3) + "}";
  const SafetensorsFile file = SafetensorsFile::open(write_file("zero.safetensors", header, "abc"));
  EXPECT_EQ(file.entries().size(), 5u);
  const Tensor z = file.tensor("z1");
  EXPECT_EQ(z.numel(), 0);
  EXPECT_EQ(z.shape(), (Shape{4, 0}));
  EXPECT_TRUE(z.defined());
  EXPECT_EQ(std::string(file.tensor("b").data_as<char>(), 1), "c");
}

TEST_F(SafetensorsTest, AcceptsHugeZeroSizeShape) {
  // A zero dimension makes the count 0 however large the others are: nothing overflows.
  const std::string header = "{\"z\":" + entry("F64", "[0, 9223372036854775807, 9223372036854775807]", 0, 0) + "}";
  const SafetensorsFile file = SafetensorsFile::open(write_file("zerohuge.safetensors", header));
  EXPECT_EQ(file.tensor("z").numel(), 0);
}

TEST_F(SafetensorsTest, RejectsZeroSizeTensorWithNonEmptyRange) {
  EXPECT_REJECTED(write_file("zero.safetensors", "{\"z\":" + entry("F32", "[0]", 0, 4) + "}", "xxxx"),
                  HasSubstr(R"(tensor "z": data_offsets [0, 4] span 4 bytes, but F32 [0] needs 0)"));
}

TEST_F(SafetensorsTest, AcceptsEmptyHeader) {
  const fs::path path = write_file("empty.safetensors", "{}");
  ASSERT_EQ(fs::file_size(path), 10u);
  const SafetensorsFile file = SafetensorsFile::open(path);
  EXPECT_TRUE(file.entries().empty());
  EXPECT_TRUE(file.metadata().empty());
  EXPECT_EQ(file.file_size(), 10u);
}

TEST_F(SafetensorsTest, AcceptsSpacePaddedHeader) {
  EXPECT_NO_THROW(SafetensorsFile::open(write_file("pad.safetensors", "{}      ")));
  const std::string header = "{\"w\":" + entry("U8", "[3]", 0, 3) + "}";
  const std::string padded = header + std::string((8 - header.size() % 8) % 8 + 8, ' ');
  const SafetensorsFile file = SafetensorsFile::open(write_file("pad2.safetensors", padded, "xyz"));
  EXPECT_EQ(std::string(file.tensor("w").data_as<char>(), 3), "xyz");
}

TEST_F(SafetensorsTest, MissingTensorNamesFileAndTensor) {
  const fs::path path = write_file("one.safetensors", "{\"w\":" + entry("U8", "[1]", 0, 1) + "}", "x");
  const SafetensorsFile file = SafetensorsFile::open(path);
  EXPECT_FALSE(file.contains("v"));
  try {
    file.tensor("v");
    ADD_FAILURE() << "tensor(\"v\") did not throw";
  } catch (const Error& e) {
    EXPECT_EQ(std::string(e.what()), path.string() + R"(: no tensor named "v")");
  }
}

TEST_F(SafetensorsTest, RejectsMissingFileAndDirectory) {
  EXPECT_REJECTED(dir_ / "absent.safetensors", HasSubstr("cannot open"));
  EXPECT_REJECTED(dir_, HasSubstr("not a regular file"));
}

// --- writer ----------------------------------------------------------------------------------------------

// Fills a tensor with bytes that differ per tensor and per position.
Tensor patterned(DType dtype, Shape shape, int seed) {
  Tensor t = Tensor::zeros(dtype, std::move(shape));
  auto* bytes = static_cast<unsigned char*>(t.mutable_data());
  for (size_t i = 0; i < t.nbytes(); ++i) bytes[i] = static_cast<unsigned char>(seed * 31 + i * 7 + 1);
  return t;
}

std::string bytes_of(const Tensor& t) { return std::string(static_cast<const char*>(t.data()), t.nbytes()); }

const std::vector<DType> kAllDTypes = {DType::F32, DType::F16, DType::BF16, DType::F64, DType::I64,
                                       DType::I32, DType::I16, DType::I8,   DType::U8,  DType::BOOL};

TEST_F(SafetensorsTest, RoundTripsEveryDtype) {
  std::vector<std::pair<std::string, Tensor>> tensors;
  int seed = 0;
  for (DType dtype : kAllDTypes) {
    // Names out of alphabetical order: the writer must keep the given order.
    tensors.emplace_back("t" + std::to_string(9 - seed) + "_" + std::string(dtype_name(dtype)),
                         patterned(dtype, {2, 3}, seed));
    ++seed;
  }
  tensors.emplace_back("scalar", patterned(DType::F32, {}, 42));
  tensors.emplace_back("empty", Tensor::zeros(DType::F16, {0, 5}));
  const std::map<std::string, std::string> metadata = {{"format", "pt"}, {"note", "caf\xc3\xa9"}};

  const fs::path path = dir_ / "all.safetensors";
  write_safetensors(path, tensors, metadata);
  const SafetensorsFile file = SafetensorsFile::open(path);

  EXPECT_EQ(file.metadata(), metadata);
  ASSERT_EQ(file.entries().size(), tensors.size());
  uint64_t offset = 0;
  for (size_t i = 0; i < tensors.size(); ++i) {
    const auto& [name, expected] = tensors[i];
    SCOPED_TRACE(name);
    const SafetensorsEntry& e = file.entries()[i];
    EXPECT_EQ(e.name, name);
    EXPECT_EQ(e.begin, offset);
    EXPECT_EQ(e.end, offset + expected.nbytes());
    offset = e.end;
    const Tensor got = file.tensor(name);
    EXPECT_EQ(got.dtype(), expected.dtype());
    EXPECT_EQ(got.shape(), expected.shape());
    EXPECT_EQ(bytes_of(got), bytes_of(expected));
    EXPECT_FALSE(got.writable());
  }

  // The header is padded with spaces to a multiple of 8, so the data section starts aligned.
  const std::string raw = read_bytes(path);
  uint64_t header_size = 0;
  for (int i = 7; i >= 0; --i) header_size = (header_size << 8) | static_cast<unsigned char>(raw[size_t(i)]);
  EXPECT_EQ(header_size % 8, 0u);
  EXPECT_EQ(raw.size(), 8 + header_size + offset);
  EXPECT_EQ(raw.substr(8, 14), "{\"__metadata__");
}

TEST_F(SafetensorsTest, WriterStartsTheDataCacheLineAligned) {
  // Header lengths of every residue mod 64 (the note grows by a byte each time): the spaces after the JSON
  // always bring the data section to a multiple of kDataAlignment (64) bytes into the file, so the first
  // tensor of a mapping, and every tensor at a multiple of 64 after it, is cache-line aligned.
  const fs::path path = dir_ / "aligned.safetensors";
  for (size_t extra = 0; extra < 64; ++extra) {
    SCOPED_TRACE(extra);
    const Tensor first = patterned(DType::BF16, {32}, 1), second = patterned(DType::F32, {3}, 2);
    write_safetensors(path, {{"first", first}, {"second", second}}, {{"note", std::string(extra, 'x')}});
    const std::string raw = read_bytes(path);
    uint64_t header_size = 0;
    for (int i = 7; i >= 0; --i) header_size = (header_size << 8) | static_cast<unsigned char>(raw[size_t(i)]);
    EXPECT_EQ((8 + header_size) % kDataAlignment, 0u);
    const SafetensorsFile file = SafetensorsFile::open(path);
    EXPECT_EQ(reinterpret_cast<uintptr_t>(file.tensor("first").data()) % kDataAlignment, 0u);
    EXPECT_EQ(reinterpret_cast<uintptr_t>(file.tensor("second").data()) % kDataAlignment, 0u);  // at 64 bytes
    EXPECT_EQ(bytes_of(file.tensor("second")), bytes_of(second));
  }
}

TEST_F(SafetensorsTest, WriteLeavesNoTempFilesAndOverwrites) {
  const fs::path path = dir_ / "w.safetensors";
  write_safetensors(path, {{"a", patterned(DType::F32, {4}, 1)}});
  write_safetensors(path, {{"b", patterned(DType::U8, {3}, 2)}});
  std::vector<std::string> names;
  for (const auto& item : fs::directory_iterator(dir_)) names.push_back(item.path().filename().string());
  EXPECT_EQ(names, std::vector<std::string>{"w.safetensors"});
  const SafetensorsFile file = SafetensorsFile::open(path);
  EXPECT_FALSE(file.contains("a"));
  EXPECT_EQ(bytes_of(file.tensor("b")), bytes_of(patterned(DType::U8, {3}, 2)));
}

TEST_F(SafetensorsTest, FailedWriteRemovesTempFile) {
  // Renaming a file over a directory fails after the temp file is complete.
  const fs::path target = dir_ / "is_a_dir";
  fs::create_directory(target);
  try {
    write_safetensors(target, {{"a", patterned(DType::F32, {4}, 1)}});
    ADD_FAILURE() << "write over a directory did not throw";
  } catch (const Error& e) {
    EXPECT_THAT(std::string(e.what()), AllOf(StartsWith(target.string() + ": "), HasSubstr("cannot rename")));
  }
  std::vector<std::string> names;
  for (const auto& item : fs::directory_iterator(dir_)) names.push_back(item.path().filename().string());
  EXPECT_EQ(names, std::vector<std::string>{"is_a_dir"});
}

TEST_F(SafetensorsTest, WriteRejectsBadInput) {
  const fs::path path = dir_ / "bad.safetensors";
  auto write_error = [&](const std::vector<std::pair<std::string, Tensor>>& tensors,
                         const std::map<std::string, std::string>& metadata = {}) -> std::string {
    try {
      write_safetensors(path, tensors, metadata);
    } catch (const Error& e) {
      return e.what();
    }
    ADD_FAILURE() << "write did not throw";
    return "";
  };
  const Tensor t = patterned(DType::U8, {2}, 0);
  EXPECT_THAT(write_error({{"a", t}, {"a", t}}), HasSubstr(R"(tensor "a": duplicate tensor name)"));
  EXPECT_THAT(write_error({{"__metadata__", t}}), HasSubstr("reserved for metadata"));
  EXPECT_THAT(write_error({{"u", Tensor()}}), HasSubstr(R"(tensor "u": tensor is undefined)"));
  EXPECT_THAT(write_error({{"bad\xff", t}}), HasSubstr("cannot encode the header"));
  EXPECT_THAT(write_error({{"a", t}}, {{"k", "bad\xff"}}), HasSubstr("cannot encode the header"));
  EXPECT_TRUE(fs::is_empty(dir_));
  EXPECT_THAT(([&] {
                try {
                  write_safetensors(dir_ / "no_such_dir" / "x.safetensors", {{"a", t}});
                } catch (const Error& e) {
                  return std::string(e.what());
                }
                return std::string();
              })(),
              HasSubstr("cannot create"));
}

// --- zero copy -------------------------------------------------------------------------------------------

// The [start, end) address range of the mapping of `path` in this process, from /proc/self/maps.
std::pair<uintptr_t, uintptr_t> mapping_of(const fs::path& path) {
  std::ifstream maps("/proc/self/maps");
  const std::string wanted = fs::canonical(path).string();
  std::string line;
  while (std::getline(maps, line)) {
    if (line.size() < wanted.size() || line.compare(line.size() - wanted.size(), wanted.size(), wanted) != 0) continue;
    std::istringstream in(line);
    uintptr_t start = 0, end = 0;
    char dash;
    in >> std::hex >> start >> dash >> end;
    return {start, end};
  }
  return {0, 0};
}

TEST_F(SafetensorsTest, TensorViewAliasesTheMapping) {
  const fs::path path = dir_ / "alias.safetensors";
  // Every tensor naturally aligned (F64 first), so every one is a view rather than an aligned copy.
  write_safetensors(path, {{"a", patterned(DType::F64, {5}, 1)},
                           {"b", patterned(DType::F32, {3}, 2)},
                           {"c", patterned(DType::I32, {7}, 3)}});
  const std::string raw = read_bytes(path);
  Tensor c;
  {
    const SafetensorsFile file = SafetensorsFile::open(path);
    const auto [start, end] = mapping_of(path);
    ASSERT_NE(start, 0u) << "no mapping of " << path << " in /proc/self/maps";
    const auto* data_start = static_cast<const std::byte*>(file.tensor("a").data());
    const size_t data_offset = file.file_size() - file.entries().back().end;  // 8 + N
    EXPECT_EQ(reinterpret_cast<uintptr_t>(data_start), start + data_offset);
    for (const SafetensorsEntry& e : file.entries()) {
      SCOPED_TRACE(e.name);
      const Tensor t = file.tensor(e.name);
      const auto address = reinterpret_cast<uintptr_t>(t.data());
      EXPECT_EQ(t.data(), data_start + e.begin);  // the entry's offset into the mapped data section
      EXPECT_GE(address, start);
      EXPECT_LE(address + t.nbytes(), end);
      EXPECT_EQ(t.data(), file.tensor(e.name).data());  // a copy would live elsewhere each time
      EXPECT_EQ(bytes_of(t), raw.substr(data_offset + e.begin, t.nbytes()));
      EXPECT_FALSE(t.writable());
      Tensor mutable_view = t;
      EXPECT_THROW(mutable_view.mutable_data(), Error);
    }
    c = file.tensor("c");
  }
  // The view keeps the mapping alive after the file object is gone; the last owner unmaps it.
  EXPECT_NE(mapping_of(path).first, 0u);
  EXPECT_EQ(bytes_of(c), bytes_of(patterned(DType::I32, {7}, 3)));
  c = Tensor();
  EXPECT_EQ(mapping_of(path).first, 0u);
}

TEST_F(SafetensorsTest, MisalignedTensorGetsAlignedReadOnlyCopy) {
  // A 3-byte U8 tensor pushes the F32 one off its 4-byte alignment.
  const float values[2] = {1.5f, -2.0f};
  const std::string header = "{\"u\":" + entry("U8", "[3]", 0, 3) + ",\"f\":" + entry("F32", "[2]", 3, 11) + "}";
  const std::string padded = header + std::string((8 - header.size() % 8) % 8, ' ');
  const SafetensorsFile file = SafetensorsFile::open(
      write_file("misaligned.safetensors", padded, "abc" + std::string(reinterpret_cast<const char*>(values), 8)));
  const Tensor f = file.tensor("f");
  EXPECT_EQ(reinterpret_cast<uintptr_t>(f.data()) % 4, 0u);
  EXPECT_FALSE(f.writable());
  EXPECT_EQ(f.to_f32(), (std::vector<float>{1.5f, -2.0f}));
}

// --- weight stores ---------------------------------------------------------------------------------------

class WeightStoreTest : public SafetensorsTest {
 protected:
  // A shard holding U8 tensors of one byte each, written by hand.
  fs::path shard(const std::string& name, const std::vector<std::string>& tensors, const fs::path& where = {}) {
    std::string header = "{";
    std::string data;
    for (size_t i = 0; i < tensors.size(); ++i) {
      // Appended piecewise: GCC 12 warns falsely (-Wrestrict) on `const char* + std::string&&`.
      if (i) header += ",";
      header += "\"" + tensors[i] + "\":" + entry("U8", "[1]", i, i + 1);
      data += char('A' + i);
    }
    header += "}";
    const fs::path path = (where.empty() ? dir_ : where) / name;
    std::ofstream out(path, std::ios::binary);
    const std::string bytes = le64(header.size()) + header + data;
    out.write(bytes.data(), std::streamsize(bytes.size()));
    return path;
  }

  fs::path index(const std::vector<std::pair<std::string, std::string>>& weight_map) {
    std::string text = R"({"metadata": {"total_size": 3}, "weight_map": {)";
    for (size_t i = 0; i < weight_map.size(); ++i)
      text += std::string(i ? ", " : "") + "\"" + weight_map[i].first + "\": \"" + weight_map[i].second + "\"";
    text += "}}";
    return write_raw("model.safetensors.index.json", text);
  }
};

#define EXPECT_INDEX_REJECTED(path, ...) \
  EXPECT_THAT(index_error(path), AllOf(StartsWith((path).string() + ": "), __VA_ARGS__))

TEST_F(WeightStoreTest, OpenFileWrapsOneFile) {
  const fs::path path = shard("model.safetensors", {"b", "a"});
  const WeightStore store = WeightStore::open_file(path);
  EXPECT_EQ(store.size(), 2u);
  EXPECT_EQ(store.names(), (std::vector<std::string>{"a", "b"}));
  EXPECT_EQ(store.file_of("a"), path);
  EXPECT_EQ(store.entry("b").begin, 0u);
  EXPECT_EQ(std::string(store.tensor("a").data_as<char>(), 1), "B");
  EXPECT_THROW(store.tensor("c"), Error);
}

TEST_F(WeightStoreTest, LoadsTwoShardsAsOne) {
  const fs::path one = shard("model-00001-of-00002.safetensors", {"layer.0.w", "layer.0.b"});
  const fs::path two = shard("model-00002-of-00002.safetensors", {"layer.1.w"});
  const WeightStore store = WeightStore::open_index(index({{"layer.0.w", "model-00001-of-00002.safetensors"},
                                                           {"layer.1.w", "model-00002-of-00002.safetensors"},
                                                           {"layer.0.b", "model-00001-of-00002.safetensors"}}));
  EXPECT_EQ(store.files().size(), 2u);
  EXPECT_EQ(store.names(), (std::vector<std::string>{"layer.0.b", "layer.0.w", "layer.1.w"}));
  EXPECT_TRUE(store.contains("layer.1.w"));
  EXPECT_FALSE(store.contains("layer.2.w"));
  EXPECT_EQ(fs::canonical(store.file_of("layer.1.w")), fs::canonical(two));
  EXPECT_EQ(fs::canonical(store.file_of("layer.0.b")), fs::canonical(one));
  EXPECT_EQ(std::string(store.tensor("layer.0.b").data_as<char>(), 1), "B");
  EXPECT_EQ(std::string(store.tensor("layer.1.w").data_as<char>(), 1), "A");
  EXPECT_EQ(store.entry("layer.0.b").begin, 1u);
  try {
    store.entry("nope");
    ADD_FAILURE() << "entry(\"nope\") did not throw";
  } catch (const Error& e) {
    EXPECT_THAT(std::string(e.what()), HasSubstr(R"(no tensor named "nope")"));
  }
}

TEST_F(WeightStoreTest, RejectsMissingShardFile) {
  shard("a.safetensors", {"x"});
  EXPECT_INDEX_REJECTED(index({{"x", "a.safetensors"}, {"y", "b.safetensors"}}),
                        HasSubstr(R"(shard "b.safetensors" named by weight_map["y"] cannot be opened)"));
}

TEST_F(WeightStoreTest, RejectsIndexTensorMissingFromShard) {
  shard("a.safetensors", {"x"});
  EXPECT_INDEX_REJECTED(index({{"x", "a.safetensors"}, {"y", "a.safetensors"}}),
                        HasSubstr(R"(tensor "y" is listed in shard "a.safetensors", which does not contain it)"));
}

TEST_F(WeightStoreTest, RejectsShardTensorMissingFromIndex) {
  shard("a.safetensors", {"x", "stray"});
  EXPECT_INDEX_REJECTED(index({{"x", "a.safetensors"}}),
                        HasSubstr(R"(shard "a.safetensors" holds tensor "stray", which the index does not list)"));
}

TEST_F(WeightStoreTest, RejectsShardNamesThatAreNotPlainFileNames) {
  const fs::path outside = dir_ / "outside";
  const fs::path inside = dir_ / "inside";
  fs::create_directories(outside);
  fs::create_directories(inside / "sub");
  shard("x.safetensors", {"x"}, outside);
  shard("x.safetensors", {"x"}, inside / "sub");
  auto index_in = [&](const std::string& shard_name) {
    const fs::path path = inside / "model.safetensors.index.json";
    std::ofstream(path) << R"({"weight_map": {"x": ")" << shard_name << R"("}})";
    return path;
  };
  for (const std::string& name : {std::string("../outside/x.safetensors"), (outside / "x.safetensors").string(),
                                  std::string("sub/x.safetensors"), std::string(".."), std::string("")}) {
    SCOPED_TRACE(name);
    const fs::path path = index_in(name);
    EXPECT_INDEX_REJECTED(path, HasSubstr("\"" + name + "\" is not a plain file name in the index directory"));
  }
}

TEST_F(WeightStoreTest, RejectsSymlinkResolvingOutsideTheDirectory) {
  const fs::path outside = dir_ / "outside";
  const fs::path inside = dir_ / "inside";
  fs::create_directories(outside);
  fs::create_directories(inside);
  const fs::path target = shard("x.safetensors", {"x"}, outside);
  fs::create_symlink(target, inside / "x.safetensors");
  const fs::path path = inside / "model.safetensors.index.json";
  std::ofstream(path) << R"({"weight_map": {"x": "x.safetensors"}})";
  EXPECT_INDEX_REJECTED(path, HasSubstr(R"(shard "x.safetensors" resolves to )"),
                        HasSubstr("outside the index directory"));
  // A symlink that stays inside the directory is fine.
  fs::create_directories(inside / "blobs");
  const fs::path blob = shard("blob", {"x"}, inside / "blobs");
  fs::remove(inside / "x.safetensors");
  fs::create_symlink(blob, inside / "x.safetensors");
  EXPECT_EQ(WeightStore::open_index(path).size(), 1u);
}

TEST_F(WeightStoreTest, RejectsSameTensorInTwoShards) {
  shard("a.safetensors", {"x", "y"});
  shard("b.safetensors", {"x", "z"});
  EXPECT_INDEX_REJECTED(index({{"x", "a.safetensors"}, {"y", "a.safetensors"}, {"z", "b.safetensors"}}),
                        HasSubstr(R"(tensor "x" is in two shards, "a.safetensors" and "b.safetensors")"));
  // The same whichever of the two shards the index names.
  EXPECT_INDEX_REJECTED(index({{"x", "b.safetensors"}, {"y", "a.safetensors"}, {"z", "b.safetensors"}}),
                        HasSubstr(R"(tensor "x" is in two shards, "a.safetensors" and "b.safetensors")"));
}

TEST_F(WeightStoreTest, RejectsTensorPlacedInTheWrongShard) {
  shard("a.safetensors", {"x"});
  shard("b.safetensors", {"y", "x2"});
  // "x2" lives in b but the index sends it to a: both "not in a" and "b holds an unplaced tensor" apply.
  EXPECT_INDEX_REJECTED(index({{"x", "a.safetensors"}, {"y", "b.safetensors"}, {"x2", "a.safetensors"}}),
                        HasSubstr(R"(tensor "x2" is listed in shard "a.safetensors", which does not contain it)"));
}

TEST_F(WeightStoreTest, RejectsDuplicateIndexEntries) {
  shard("a.safetensors", {"x"});
  shard("b.safetensors", {"y"});
  const fs::path path =
      write_raw("model.safetensors.index.json", R"({"weight_map": {"x": "a.safetensors", "x": "b.safetensors"}})");
  EXPECT_INDEX_REJECTED(path, HasSubstr(R"(duplicate key "x" in object "weight_map")"));
}

TEST_F(WeightStoreTest, RejectsMalformedIndex) {
  EXPECT_INDEX_REJECTED(write_raw("i1.json", "{\"weight_map\": "), HasSubstr("not valid JSON"));
  EXPECT_INDEX_REJECTED(write_raw("i2.json", "[]"), HasSubstr("index is not a JSON object, got array"));
  EXPECT_INDEX_REJECTED(write_raw("i3.json", R"({"metadata": {}})"), HasSubstr(R"(missing field "weight_map")"));
  EXPECT_INDEX_REJECTED(write_raw("i4.json", R"({"weight_map": []})"),
                        HasSubstr(R"("weight_map" must be an object, got array)"));
  EXPECT_INDEX_REJECTED(write_raw("i5.json", R"({"weight_map": {"x": 3}})"),
                        HasSubstr(R"(weight_map["x"] must be a shard file name string, got number)"));
  EXPECT_INDEX_REJECTED(write_raw("i6.json", R"({"metadata": 1, "weight_map": {}})"),
                        HasSubstr(R"("metadata" must be an object, got number)"));
  EXPECT_INDEX_REJECTED(dir_ / "absent.json", HasSubstr("cannot open index"));
}

TEST_F(WeightStoreTest, CorruptShardErrorNamesIndexAndShard) {
  const fs::path bad = write_raw("a.safetensors", "short");
  const fs::path path = index({{"x", "a.safetensors"}});
  EXPECT_INDEX_REJECTED(path, HasSubstr("a.safetensors: file is 5 bytes, shorter than the 8-byte header length"));
}

// Kilobytes of `path`'s mapping in this process's page tables (the Rss of its /proc/self/smaps entry).
long mapped_rss_kb(const std::filesystem::path& path) {
  std::ifstream smaps("/proc/self/smaps");
  const std::string name = std::filesystem::canonical(path).string();
  std::string line;
  bool inside = false;
  long rss = 0;
  while (std::getline(smaps, line)) {
    if (!line.empty() && std::isxdigit(static_cast<unsigned char>(line[0])) && line.find('-') != std::string::npos &&
        line.find(' ') != std::string::npos) {
      inside = line.size() >= name.size() && line.compare(line.size() - name.size(), name.size(), name) == 0;
    } else if (inside && line.rfind("Rss:", 0) == 0) {
      rss += std::stol(line.substr(4));
    }
  }
  return rss;
}

// prefault() puts the whole file into the mapping's page tables (what an engine's first call would otherwise
// fault in page by page); open() alone maps only what it reads, the header.
TEST_F(SafetensorsTest, PrefaultMapsTheWholeFileIntoThePageTables) {
  const fs::path file = dir_ / "w.safetensors";
  const int64_t floats = 16 << 20 >> 2;  // 16 MiB
  write_safetensors_streamed(file, {{"w", DType::F32, {floats}}}, {}, [](size_t, std::vector<std::byte>& bytes) {
    for (size_t i = 0; i < bytes.size(); i += 4096) bytes[i] = std::byte{1};
  });
  const SafetensorsFile st = SafetensorsFile::open(file);
  const long before = mapped_rss_kb(file);
  EXPECT_LT(before, 4 * 1024) << "open() maps in only what it reads";
  st.prefault();
  EXPECT_GE(mapped_rss_kb(file), 16 * 1024) << "after prefault() every page of the 16 MiB file is mapped";
}

}  // namespace
}  // namespace wam
