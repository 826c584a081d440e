// `wam convert --check-weights` (importer/weight_check.h): the scan itself on every float dtype, then the
// command end to end on synthesized exports with a NaN or an Inf written into one tensor of the base weights,
// a shard, the adapter and the scheduler: the convert fails naming the file, the tensor and the first bad
// index, and writes no bundle.
#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <fstream>
#include <limits>
#include <nlohmann/json.hpp>

#include "importer/safetensors.h"
#include "importer/weight_check.h"
#include "tests/test_util.h"
#include "tests/tools/run_wam.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using testing::run_wam;
using testing::throws_with;
using testing::WamResult;

// Overwrites element `index` of tensor `name` in the safetensors file at `path` with `bits` (its raw bytes).
template <class Bits>
void poke(const fs::path& path, const std::string& name, int64_t index, Bits bits) {
  uint64_t offset = 0;
  {
    const SafetensorsFile file = SafetensorsFile::open(path);
    const SafetensorsEntry& e = file.entry(name);
    ASSERT_EQ(dtype_size(e.dtype), sizeof(Bits)) << name;
    ASSERT_LT(uint64_t(index) * sizeof(Bits), e.end - e.begin) << name;
    std::ifstream in(path, std::ios::binary);
    uint64_t header = 0;
    unsigned char length[8];
    in.read(reinterpret_cast<char*>(length), 8);
    for (int i = 7; i >= 0; --i) header = (header << 8) | length[i];
    offset = 8 + header + e.begin + uint64_t(index) * sizeof(Bits);
  }
  std::fstream out(path, std::ios::binary | std::ios::in | std::ios::out);
  out.seekp(std::streamoff(offset));
  out.write(reinterpret_cast<const char*>(&bits), sizeof bits);
  ASSERT_TRUE(out.good()) << path;
}

uint32_t f32_bits(float v) {
  uint32_t bits;
  std::memcpy(&bits, &v, 4);
  return bits;
}

Tensor tensor_of(DType dtype, const std::vector<uint64_t>& bits) {
  Tensor t = Tensor::zeros(dtype, {int64_t(bits.size())});
  auto* out = static_cast<unsigned char*>(t.mutable_data());
  for (size_t i = 0; i < bits.size(); ++i) std::memcpy(out + i * dtype_size(dtype), &bits[i], dtype_size(dtype));
  return t;
}

TEST(FirstNonfinite, FindsNanAndInfInEveryFloatDtypeAndNothingElse) {
  const float max = std::numeric_limits<float>::max(), tiny = std::numeric_limits<float>::denorm_min();
  const uint64_t nan32 = f32_bits(std::nanf("")), inf32 = f32_bits(INFINITY), ninf32 = f32_bits(-INFINITY);
  EXPECT_EQ(first_nonfinite(tensor_of(DType::F32, {f32_bits(1), f32_bits(max), f32_bits(-max), f32_bits(tiny), f32_bits(0)})), -1);
  EXPECT_EQ(first_nonfinite(tensor_of(DType::F32, {f32_bits(1), f32_bits(2), nan32, inf32})), 2);
  EXPECT_EQ(first_nonfinite(tensor_of(DType::F32, {f32_bits(1), ninf32})), 1);
  double d_inf = INFINITY, d_max = std::numeric_limits<double>::max();
  uint64_t d_inf_bits, d_max_bits;
  std::memcpy(&d_inf_bits, &d_inf, 8);
  std::memcpy(&d_max_bits, &d_max, 8);
  EXPECT_EQ(first_nonfinite(tensor_of(DType::F64, {d_max_bits, 0, d_inf_bits})), 2);
  EXPECT_EQ(first_nonfinite(tensor_of(DType::F64, {d_max_bits, 1})), -1);
  // bf16: 0x7f7f is the largest finite value, 0x7f80 +Inf, 0xff81 a NaN; f16: 0x7bff largest, 0x7c00 +Inf, 0xfe00 NaN.
  EXPECT_EQ(first_nonfinite(tensor_of(DType::BF16, {0x7f7f, 0xff7f, 0x0001})), -1);
  EXPECT_EQ(first_nonfinite(tensor_of(DType::BF16, {0x3f80, 0xff81})), 1);
  EXPECT_EQ(first_nonfinite(tensor_of(DType::BF16, {0x7f80})), 0);
  EXPECT_EQ(first_nonfinite(tensor_of(DType::F16, {0x7bff, 0xfbff, 0x0001})), -1);
  EXPECT_EQ(first_nonfinite(tensor_of(DType::F16, {0x3c00, 0x3c00, 0x7c00})), 2);
  EXPECT_EQ(first_nonfinite(tensor_of(DType::F16, {0xfe00})), 0);
  // Integer dtypes hold no NaN, whatever their bits.
  EXPECT_EQ(first_nonfinite(tensor_of(DType::I32, {0x7f800000u, 0xffffffffu})), -1);
  EXPECT_EQ(first_nonfinite(tensor_of(DType::U8, {0xff})), -1);
  EXPECT_EQ(first_nonfinite(Tensor::zeros(DType::F32, {0, 3})), -1);
}

TEST(CheckWeightsFinite, NamesFileTensorIndexCoordinatesAndCount) {
  testing::TempDir tmp;
  Tensor w = Tensor::zeros(DType::F16, {2, 3});
  w.mutable_data_as<uint16_t>()[4] = 0x7c00;  // +Inf at [1, 1]
  w.mutable_data_as<uint16_t>()[5] = 0xfe00;  // NaN
  Tensor ok = Tensor::from_f32({2}, {1.0f, -2.0f});
  const fs::path path = tmp / "w.safetensors";
  write_safetensors(path, {{"ok", ok}, {"w", w}, {"ids", Tensor::zeros(DType::I64, {3})}});
  EXPECT_TRUE(throws_with([&] { check_weights_finite({path}); },
                          {"1 of 2 weight tensors hold NaN or Inf", path.string() + ": tensor 'w' (F16[2, 3]): inf at index 4 [1, 1] and 1 more"}));
  write_safetensors(path, {{"ok", ok}});
  const WeightCheck check = check_weights_finite({path});
  EXPECT_EQ(check.tensors, 1);
  EXPECT_EQ(check.values, 2);
}

class CheckWeightsCli : public ::testing::Test {
 protected:
  fs::path synth(const std::vector<std::string>& extra) {
    const fs::path dir = tmp / "export";
    std::vector<std::string> args = {"synth", "--preset", "tiny", "-o", dir.string()};
    args.insert(args.end(), extra.begin(), extra.end());
    const WamResult r = run_wam(args, tmp.path());
    EXPECT_EQ(r.code, 0) << r;
    return dir;
  }
  WamResult convert(const fs::path& dir) {
    return run_wam({"convert", dir.string(), "-o", bundle().string(), "--check-weights"}, tmp.path());
  }
  fs::path bundle() const { return tmp / "model.wamb"; }

  // Fails with the one report naming file, tensor and index, and leaves no bundle behind.
  ::testing::AssertionResult rejected(const WamResult& r, const std::vector<std::string>& parts) {
    if (r.code != 1) return ::testing::AssertionFailure() << "expected exit 1\n" << r;
    if (r.err.rfind("wam: error: --check-weights: 1 of ", 0) != 0) return ::testing::AssertionFailure() << "unexpected stderr\n" << r;
    for (const std::string& p : parts)
      if (r.err.find(p) == std::string::npos) return ::testing::AssertionFailure() << "stderr lacks '" << p << "'\n" << r;
    if (fs::exists(bundle())) return ::testing::AssertionFailure() << "a bundle was written";
    return ::testing::AssertionSuccess();
  }

  testing::TempDir tmp;
};

TEST_F(CheckWeightsCli, ACleanExportConvertsAndReportsTheScan) {
  const fs::path dir = synth({});
  const WamResult r = run_wam({"convert", dir.string(), "-o", bundle().string(), "--check-weights", "--json"}, tmp.path());
  ASSERT_EQ(r.code, 0) << r;
  EXPECT_NE(r.err.find("checked 254 weight tensors"), std::string::npos) << r;
  EXPECT_NE(r.err.find("all finite"), std::string::npos) << r;
  EXPECT_EQ(nlohmann::json::parse(r.out)["weights_checked"]["tensors"], 254) << r;
  EXPECT_TRUE(fs::exists(bundle()));
}

TEST_F(CheckWeightsCli, NanInTheBaseWeights) {
  const fs::path dir = synth({});
  poke(dir / "model.safetensors", "mixtures.action.blocks.1.ffn.0.weight", 37, f32_bits(std::nanf("")));
  EXPECT_TRUE(rejected(convert(dir), {(dir / "model.safetensors").string(), "tensor 'mixtures.action.blocks.1.ffn.0.weight' (F32[64, 32]): nan at index 37 [1, 5]"}));
}

TEST_F(CheckWeightsCli, InfInABf16Adapter) {
  const fs::path dir = synth({"--dtype", "bf16"});
  const std::string key = "base_model.model.mixtures.action.blocks.0.self_attn.q.lora_A.weight";
  poke(dir / "adapter" / "adapter_model.safetensors", key, 0, uint16_t(0xff80));  // -Inf
  EXPECT_TRUE(rejected(convert(dir), {(dir / "adapter" / "adapter_model.safetensors").string(), "tensor '" + key + "' (BF16[4, 32]): -inf at index 0 [0, 0]"}));
}

TEST_F(CheckWeightsCli, NanInTheScheduler) {
  const fs::path dir = synth({});
  const fs::path file = dir / "scheduler.safetensors";
  const std::string name = SafetensorsFile::open(file).entries().back().name;
  poke(file, name, 0, f32_bits(-std::nanf("")));
  EXPECT_TRUE(rejected(convert(dir), {file.string() + ": tensor '" + name + "'", "nan at index 0"}));
}

TEST_F(CheckWeightsCli, InfInTheSecondShard) {
  const fs::path dir = synth({"--shards", "2"});
  const fs::path shard = dir / "model-00002-of-00002.safetensors";
  const std::string name = SafetensorsFile::open(shard).entries().front().name;
  poke(shard, name, 1, f32_bits(INFINITY));
  EXPECT_TRUE(rejected(convert(dir), {shard.string() + ": tensor '" + name + "'", "inf at index 1"}));
}

}  // namespace
}  // namespace wam
