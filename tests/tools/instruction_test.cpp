// `wam run --instruction TASK --text-cache DIR` end to end (the real binary, WAM_CLI): the instruction's text from a
// cache entry is the same call, bit for bit, as `--inputs` with that text upcast and an all-ones text_mask, on the
// engine (a bundle) and on the reference executor (an export); the output replays the call; and each misuse is
// one error line naming the flag, file or tensor.
#include <gtest/gtest.h>

#include <cstring>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "importer/prompt_template.h"
#include "importer/safetensors.h"
#include "runtime/text_cache.h"
#include "tests/test_util.h"
#include "tests/tools/cli_fixture.h"
#include "tests/tools/run_wam.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;
using Result = testing::WamResult;

constexpr int64_t kTextLen = 8, kTextDim = 32;  // the tiny preset's context

class Instruction : public testing::CliFixture {
 protected:
  static std::string prompt_of(const std::string& instruction) { return format_prompt(kFastWamPromptTemplate, instruction); }

  // The embeddings of an entry: `real` token rows of values exact in bf16 (keyed by `salt`), then zeroed pads.
  static std::vector<float> embeddings(int64_t real, int salt) {
    std::vector<float> v(size_t(kTextLen * kTextDim), 0.0f);
    for (int64_t r = 0; r < real; ++r)
      for (int64_t k = 0; k < kTextDim; ++k) v[size_t(r * kTextDim + k)] = float(int(r * 13 + k * 7 + salt) % 23 - 11) * 0.125f;
    return v;
  }

  // Writes the entry of `instruction` into `cache` (BF16 text, the tokenizer mask); returns the embeddings.
  std::vector<float> write_entry(const fs::path& cache, const std::string& instruction, int64_t real, int salt) {
    fs::create_directories(cache);
    const std::vector<float> values = embeddings(real, salt);
    Tensor text = Tensor::zeros(DType::BF16, {kTextLen, kTextDim});
    for (size_t i = 0; i < values.size(); ++i) text.mutable_data_as<uint16_t>()[i] = f32_to_bf16(values[i]);
    Tensor mask = Tensor::zeros(DType::U8, {kTextLen});
    for (int64_t i = 0; i < real; ++i) mask.mutable_data_as<uint8_t>()[i] = 1;
    const std::string prompt = prompt_of(instruction);
    write_safetensors(cache / text_cache_entry_name(prompt, kTextLen), {{"text", text}, {"text_mask", mask}},
                      {{"prompt", prompt}, {"prompt_sha256", sha256_hex(prompt)}});
    return values;
  }

  static void expect_same_outputs(const fs::path& a, const fs::path& b) {
    const SafetensorsFile x = SafetensorsFile::open(a), y = SafetensorsFile::open(b);
    for (const char* name : {"action", "action_normalized", "preview"}) {
      const Tensor p = x.tensor(name), q = y.tensor(name);
      ASSERT_EQ(p.nbytes(), q.nbytes()) << name;
      EXPECT_EQ(std::memcmp(p.data(), q.data(), p.nbytes()), 0) << name << " differs between " << a << " and " << b;
    }
  }

  // The cache and `--inputs` paths of one call on `target` (a bundle or an export), compared bit for bit.
  void check_equals_inputs(const fs::path& target) {
    const fs::path cache = tmp / "cache";
    const std::string task = "put the red block in the basket";
    const std::vector<float> values = write_entry(cache, task, 3, 0);

    const fs::path via_cache = tmp / "via-cache.safetensors";
    Result r = wam({"run", target.string(), "--instruction", task, "--text-cache", cache.string(), "--policy", "fixed:4",
                    "--seed", "3", "-o", via_cache.string(), "--json"});
    ASSERT_EQ(r.code, 0) << r;
    const json j = json::parse(r.out);
    EXPECT_EQ(j["instruction"]["prompt"], prompt_of(task));
    EXPECT_EQ(j["instruction"]["real_tokens"], 3);
    EXPECT_EQ(j["generated_inputs"], json::parse(R"(["noise", "obs_latent", "state"])")) << "text is not generated";

    // The output holds what was fed: the upcast text and the all-ones mask (upstream's), and says which prompt.
    const SafetensorsFile out = SafetensorsFile::open(via_cache);
    EXPECT_EQ(out.entry("text").dtype, DType::F32);
    EXPECT_EQ(out.tensor("text").to_f32(), values);
    EXPECT_EQ(out.entry("text_mask").dtype, DType::U8);
    for (int64_t i = 0; i < kTextLen; ++i) EXPECT_EQ(out.tensor("text_mask").data_as<uint8_t>()[i], 1);
    EXPECT_EQ(out.metadata().at("prompt"), prompt_of(task));
    EXPECT_EQ(out.metadata().at("text_cache_entry"), text_cache_entry_name(prompt_of(task), kTextLen));

    // The same text given as a tensor file, made independently of the cache: the same call, bit for bit.
    const fs::path text_file = tmp / "text.safetensors", via_inputs = tmp / "via-inputs.safetensors";
    write_safetensors(text_file, {{"text", Tensor::from_f32({kTextLen, kTextDim}, values)},
                                  {"text_mask", Tensor::from_f32({kTextLen}, std::vector<float>(kTextLen, 1.0f))}});
    r = wam({"run", target.string(), "--inputs", text_file.string(), "--policy", "fixed:4", "--seed", "3", "-o", via_inputs.string()});
    ASSERT_EQ(r.code, 0) << r;
    expect_same_outputs(via_cache, via_inputs);

    // The output replays the call without the cache.
    const fs::path replay = tmp / "replay.safetensors";
    r = wam({"run", target.string(), "--inputs", via_cache.string(), "--policy", "fixed:4", "-o", replay.string(), "--json"});
    ASSERT_EQ(r.code, 0) << r;
    EXPECT_FALSE(json::parse(r.out).contains("generated_inputs")) << r.out;
    expect_same_outputs(via_cache, replay);

    // And the text matters: another instruction's entry gives another action.
    const std::string other = "open the drawer";
    write_entry(cache, other, 5, 4);
    const fs::path via_other = tmp / "via-other.safetensors";
    r = wam({"run", target.string(), "--instruction", other, "--text-cache", cache.string(), "--policy", "fixed:4", "--seed", "3",
             "-o", via_other.string()});
    ASSERT_EQ(r.code, 0) << r;
    EXPECT_NE(SafetensorsFile::open(via_other).tensor("action").to_f32(), out.tensor("action").to_f32());
  }

};

TEST_F(Instruction, EqualsTheSameTextAsInputsOnTheEngine) { check_equals_inputs(bundle()); }

TEST_F(Instruction, EqualsTheSameTextAsInputsOnTheReferenceExecutor) { check_equals_inputs(model()); }

TEST_F(Instruction, BothFlagsOrNeither) {
  const std::string out = (tmp / "out.safetensors").string();
  EXPECT_TRUE(fails_with({"run", bundle().string(), "--instruction", "x", "-o", out}, {"--instruction: needs --text-cache DIR"}));
  EXPECT_TRUE(fails_with({"run", bundle().string(), "--text-cache", tmp.path().string(), "-o", out},
                         {"--text-cache: needs --instruction"}));
  EXPECT_TRUE(fails_with({"run", bundle().string(), "--instruction", "", "--text-cache", tmp.path().string(), "-o", out},
                         {"--instruction: empty"}));
  EXPECT_FALSE(fs::exists(out));
}

TEST_F(Instruction, ExclusiveWithATextInput) {
  const fs::path cache = tmp / "cache";
  write_entry(cache, "x", 2, 0);
  const std::string out = (tmp / "out.safetensors").string();
  for (const char* name : {"text", "text_mask"}) {
    SCOPED_TRACE(name);
    const fs::path file = tmp / (std::string(name) + ".safetensors");
    write_safetensors(file, {{name, Tensor::zeros(DType::F32, std::string(name) == "text" ? Shape{kTextLen, kTextDim} : Shape{kTextLen})}});
    EXPECT_TRUE(fails_with({"run", bundle().string(), "--inputs", file.string(), "--instruction", "x", "--text-cache", cache.string(),
                            "-o", out},
                           {file.string(), "tensor '" + std::string(name) + "'", "--instruction"}));
  }
}

TEST_F(Instruction, AMissingEntryNamesThePromptTheFileAndTheScripts) {
  const fs::path cache = tmp / "cache";
  write_entry(cache, "something else", 2, 0);
  const std::string task = "stack the bowls";
  EXPECT_TRUE(fails_with({"run", bundle().string(), "--instruction", task, "--text-cache", cache.string(), "-o",
                          (tmp / "out.safetensors").string()},
                         {"--text-cache: " + cache.string() + ": no entry for the prompt \"" + prompt_of(task) + "\"",
                          text_cache_entry_name(prompt_of(task), kTextLen), "scripts/embed-instructions", "scripts/import-fastwam text"}));
}

TEST_F(Instruction, AnEntryOfAnotherModelIsRefused) {
  // An entry made for the release's 128 rows, under this model's name: its shape names the file.
  const fs::path cache = tmp / "cache";
  fs::create_directories(cache);
  const std::string prompt = prompt_of("x");
  const fs::path file = cache / text_cache_entry_name(prompt, kTextLen);
  Tensor mask = Tensor::zeros(DType::U8, {128});
  mask.mutable_data_as<uint8_t>()[0] = 1;
  write_safetensors(file, {{"text", Tensor::zeros(DType::BF16, {128, 4096})}, {"text_mask", mask}}, {{"prompt", prompt}});
  EXPECT_TRUE(fails_with({"run", bundle().string(), "--instruction", "x", "--text-cache", cache.string(), "-o",
                          (tmp / "out.safetensors").string()},
                         {file.string(), "text: shape [128, 4096], but this model needs [8, 32]"}));
}

TEST_F(Instruction, AModelWithoutATemplateSaysSo) {
  // An export from before context.prompt_template: --instruction cannot know the prompt.
  const fs::path dir = tmp / "old";
  ASSERT_EQ(wam({"synth", "--preset", "tiny", "-o", dir.string()}).code, 0);
  json config = json::parse(testing::read_text_file(dir / "config.json"));
  config["context"].erase("prompt_template");
  std::ofstream(dir / "config.json") << config.dump(2);
  const fs::path cache = tmp / "cache";
  write_entry(cache, "x", 2, 0);
  EXPECT_TRUE(fails_with({"run", dir.string(), "--instruction", "x", "--text-cache", cache.string(), "-o", (tmp / "o.safetensors").string()},
                         {"--instruction: this model's config has no context.prompt_template"}));
}

}  // namespace
}  // namespace wam
