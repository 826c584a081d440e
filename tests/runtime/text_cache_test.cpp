// The text cache (runtime/text_cache.h) and the prompt template (importer/prompt_template.h): formatting with
// Python's str.format rules, entry names as upstream names its cache files, and every refusal of a bad entry.
#include "runtime/text_cache.h"

#include <gtest/gtest.h>

#include <cmath>
#include <limits>
#include <map>
#include <string>
#include <vector>

#include "base/error.h"
#include "importer/prompt_template.h"
#include "importer/safetensors.h"
#include "importer/synth.h"
#include "tests/test_util.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using testing::throws_with;

TEST(PromptTemplate, FormatsAsPythonsStrFormat) {
  EXPECT_EQ(format_prompt(kFastWamPromptTemplate, "pick up the cup"),
            "A video recorded from a robot's point of view executing the following instruction: pick up the cup");
  EXPECT_EQ(format_prompt("{{task}} is {task}", "x"), "{task} is x");        // escapes are literal braces
  EXPECT_EQ(format_prompt("}}{task}{{", "x"), "}x{");
  EXPECT_EQ(format_prompt("{task}/{task}", "ab"), "ab/ab");                  // every occurrence
  EXPECT_EQ(format_prompt("do: {task}", "{place} }{"), "do: {place} }{");    // the instruction is not a template
  EXPECT_EQ(format_prompt("{task}", ""), "");
}

TEST(PromptTemplate, RefusesWhatPythonWouldNotFormatTheSameWay) {
  EXPECT_TRUE(throws_with([] { check_prompt_template("nothing"); }, {"no {task} field"}));
  EXPECT_TRUE(throws_with([] { check_prompt_template("{{task}}"); }, {"no {task} field"}));
  EXPECT_TRUE(throws_with([] { check_prompt_template("{task} {0}"); }, {"field {0} at offset 7 is not {task}"}));
  EXPECT_TRUE(throws_with([] { check_prompt_template("{}{task}"); }, {"field {} at offset 0"}));
  EXPECT_TRUE(throws_with([] { check_prompt_template("{task:>9}"); }, {"field {task:>9} at offset 0"}));
  EXPECT_TRUE(throws_with([] { check_prompt_template("{task.upper}"); }, {"field {task.upper}"}));
  EXPECT_TRUE(throws_with([] { check_prompt_template("{task:{w}}"); }, {"field {task:{w}} at offset 0"}));
  EXPECT_TRUE(throws_with([] { check_prompt_template("{task} } "); }, {"a single '}' at offset 7"}));
  EXPECT_TRUE(throws_with([] { check_prompt_template("{task} {tas"); }, {"the '{' at offset 7 has no closing '}'"}));
  EXPECT_TRUE(throws_with([] { format_prompt("{task", "x"); }, {"has no closing '}'"}));
}

// Upstream's cache file name with the engine's extension; the length is the model's context.text_len.
TEST(TextCache, EntryNameIsUpstreamsCacheName) {
  EXPECT_EQ(text_cache_entry_name(format_prompt(kFastWamPromptTemplate, "put the red block in the basket"), 128),
            "0fe47dedbe7415e1a8c348441824555f22ceef8ea915d5e360c2f19adb76df61.t5_len128.wan22ti2v5b.safetensors");
  EXPECT_EQ(text_cache_entry_name("abc", 8), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad.t5_len8.wan22ti2v5b.safetensors");
}

TEST(TextCache, ModelPromptNeedsATemplateAndAnInstruction) {
  ModelConfig c = preset_config("tiny");
  EXPECT_EQ(model_prompt(c, "open the drawer"), format_prompt(kFastWamPromptTemplate, "open the drawer"));
  EXPECT_TRUE(throws_with([&] { model_prompt(c, ""); }, {"--instruction: empty"}));
  c.prompt_template.clear();
  EXPECT_TRUE(throws_with([&] { model_prompt(c, "open the drawer"); }, {"--instruction", "no context.prompt_template", kFastWamPromptTemplate}));
}

class TextCacheEntryTest : public ::testing::Test {
 protected:
  const ModelConfig c = preset_config("tiny");  // text_len 8, text_dim 32
  const int64_t L = c.text_len, D = c.action.text_dim;
  const std::string instruction = "put the red block in the basket";
  const std::string prompt = model_prompt(c, instruction);
  testing::TempDir dir;

  // Row r, column k of a valid entry's embeddings: exact in bf16 (a few mantissa bits), distinct per element.
  static float value(int64_t r, int64_t k) { return float(int(r * 37 + k * 11) % 29 - 14) * 0.0625f; }

  struct Spec {
    DType text_dtype = DType::BF16;
    Shape text_shape;
    DType mask_dtype = DType::U8;
    std::vector<int> mask;  // values of text_mask
    std::map<std::string, std::string> metadata;
    bool with_text = true, with_mask = true, extra = false;
    float pad_value = 0.0f;  // written into the pad rows
  };

  Spec good() const {
    Spec s;
    s.text_shape = {L, D};
    s.mask = {1, 1, 1, 0, 0, 0, 0, 0};  // 3 real tokens
    s.metadata = {{"prompt", prompt}, {"prompt_sha256", sha256_hex(prompt)}, {"tokenizer", "google/umt5-xxl"}};
    return s;
  }

  // Writes `s` as the entry of `prompt` in dir (or to `file`); returns its path.
  fs::path write(const Spec& s, fs::path file = {}) const {
    if (file.empty()) file = dir.path() / text_cache_entry_name(prompt, L);
    std::vector<std::pair<std::string, Tensor>> tensors;
    if (s.with_text) {
      Tensor t = Tensor::zeros(s.text_dtype, s.text_shape);
      const int64_t rows = s.text_shape.at(0), cols = s.text_shape.size() > 1 ? s.text_shape[1] : 1;
      for (int64_t r = 0; r < rows; ++r)
        for (int64_t k = 0; k < cols; ++k) {
          const bool real = r < int64_t(s.mask.size()) && s.mask[size_t(r)] == 1;
          const float v = real ? value(r, k) : s.pad_value;
          if (s.text_dtype == DType::BF16) t.mutable_data_as<uint16_t>()[r * cols + k] = f32_to_bf16(v);
          else if (s.text_dtype == DType::F32) t.mutable_data_as<float>()[r * cols + k] = v;
          else t.mutable_data_as<uint16_t>()[r * cols + k] = f32_to_f16(v);
        }
      tensors.emplace_back("text", t);
    }
    if (s.with_mask) {
      Tensor m = Tensor::zeros(s.mask_dtype, {int64_t(s.mask.size())});
      for (size_t i = 0; i < s.mask.size(); ++i) {
        if (s.mask_dtype == DType::U8) m.mutable_data_as<uint8_t>()[i] = uint8_t(s.mask[i]);
        else m.mutable_data_as<float>()[i] = float(s.mask[i]);
      }
      tensors.emplace_back("text_mask", m);
    }
    if (s.extra) tensors.emplace_back("context", Tensor::zeros(DType::F32, {1}));
    write_safetensors(file, tensors, s.metadata);
    return file;
  }

  TextCacheEntry read() const { return read_text_cache(c, instruction, dir.path()); }
  ::testing::AssertionResult refused(const Spec& s, const std::vector<std::string>& parts) {
    const fs::path file = write(s);
    std::vector<std::string> all = {file.string()};
    all.insert(all.end(), parts.begin(), parts.end());
    return throws_with([&] { read(); }, all);
  }
};

TEST_F(TextCacheEntryTest, ReadsWhatTheModelIsFed) {
  for (DType dtype : {DType::BF16, DType::F32}) {
    SCOPED_TRACE(std::string(dtype_name(dtype)));
    Spec s = good();
    s.text_dtype = dtype;
    const fs::path file = write(s);
    const TextCacheEntry e = read();
    EXPECT_EQ(e.prompt, prompt);
    EXPECT_EQ(e.path, file);
    EXPECT_EQ(e.real_tokens, 3);
    ASSERT_EQ(e.text.dtype(), DType::F32);
    ASSERT_EQ(e.text.shape(), (Shape{L, D}));
    const float* t = e.text.data_as<float>();
    for (int64_t r = 0; r < L; ++r)
      for (int64_t k = 0; k < D; ++k) ASSERT_EQ(t[r * D + k], r < 3 ? value(r, k) : 0.0f) << r << ", " << k;
    ASSERT_EQ(e.text_mask.dtype(), DType::U8);
    ASSERT_EQ(e.text_mask.shape(), (Shape{L}));
    for (int64_t i = 0; i < L; ++i) EXPECT_EQ(e.text_mask.data_as<uint8_t>()[i], 1) << "upstream attends to every row";
  }
}

TEST_F(TextCacheEntryTest, ThePromptOrItsHashIdentifiesTheEntry) {
  Spec s = good();
  s.metadata.erase("prompt");  // converted from an upstream cache file without its prompt: the hash alone
  write(s);
  EXPECT_EQ(read().real_tokens, 3);
  s = good();
  s.metadata.erase("prompt_sha256");
  write(s);
  EXPECT_EQ(read().real_tokens, 3);
  s.mask = {1, 1, 1, 1, 1, 1, 1, 1};  // a prompt as long as text_len: no padding
  write(s);
  EXPECT_EQ(read().real_tokens, 8);
}

TEST_F(TextCacheEntryTest, AMissingEntrySaysWhatToRun) {
  const std::string name = text_cache_entry_name(prompt, L);
  const std::string hash = name.substr(0, 64);
  EXPECT_TRUE(throws_with([&] { read(); },
                          {dir.path().string() + ": no entry for the prompt \"" + prompt + "\"", "(expected " + name + ")",
                           "scripts/embed-instructions --into '" + dir.path().string() + "' --instruction '" + instruction + "' --text-len 8",
                           "scripts/import-fastwam text " + hash + ".t5_len8.wan22ti2v5b.pt --into '" + dir.path().string() +
                               "' --text-len 8 --text-dim 32"}));
  // Another template than upstream's is passed on; the shell words survive quotes in the instruction.
  ModelConfig other = c;
  other.prompt_template = "Do {task}.";
  EXPECT_TRUE(throws_with([&] { read_text_cache(other, instruction, dir.path()); },
                          {"--instruction '" + instruction + "' --template 'Do {task}.' --text-len 8"}));
  EXPECT_TRUE(throws_with([&] { read_text_cache(c, "it's", dir.path()); }, {"--instruction 'it'\\''s'"}));
  EXPECT_TRUE(throws_with([&] { read_text_cache(c, instruction, dir.path() / "none"); }, {"none: no such directory"}));
  write(good(), dir.path() / "file");
  EXPECT_TRUE(throws_with([&] { read_text_cache(c, instruction, dir.path() / "file"); }, {"file: not a directory"}));
}

TEST_F(TextCacheEntryTest, RefusesAnEntryOfAnotherPrompt) {
  Spec s = good();
  s.metadata["prompt"] = "A video of something else";
  s.metadata.erase("prompt_sha256");
  EXPECT_TRUE(refused(s, {"the entry is of the prompt \"A video of something else\", not \"" + prompt + "\"", "renamed file, or a hash collision"}));
  s = good();
  s.metadata["prompt_sha256"] = sha256_hex("other");
  EXPECT_TRUE(refused(s, {"prompt_sha256 is " + sha256_hex("other"), "hashes to " + sha256_hex(prompt), "renamed"}));
  s = good();
  s.metadata.clear();
  EXPECT_TRUE(refused(s, {"no prompt and no prompt_sha256 in __metadata__"}));
}

TEST_F(TextCacheEntryTest, RefusesWrongTensorsShapesAndDtypes) {
  Spec s = good();
  s.text_shape = {L, D + 1};
  EXPECT_TRUE(refused(s, {"text: shape [8, 33], but this model needs [8, 32]", "another model"}));
  s = good();
  s.text_shape = {L - 1, D};
  s.mask = {1, 1, 1, 0, 0, 0, 0};
  EXPECT_TRUE(refused(s, {"text: shape [7, 32], but this model needs [8, 32]"}));
  s = good();
  s.text_dtype = DType::F16;
  EXPECT_TRUE(refused(s, {"text: dtype F16, expected BF16 or F32"}));
  s = good();
  s.mask_dtype = DType::F32;
  EXPECT_TRUE(refused(s, {"text_mask: dtype F32, expected U8"}));
  s = good();
  s.mask = {1, 1, 1, 0, 0, 0, 0, 0, 0};
  EXPECT_TRUE(refused(s, {"text_mask: shape [9], expected [8]"}));
  s = good();
  s.with_mask = false;
  EXPECT_TRUE(refused(s, {"missing tensor 'text_mask'"}));
  s = good();
  s.with_text = false;
  EXPECT_TRUE(refused(s, {"missing tensor 'text'"}));
  s = good();
  s.extra = true;
  EXPECT_TRUE(refused(s, {"tensor 'context': not part of a text-cache entry"}));
}

TEST_F(TextCacheEntryTest, RefusesBadMasksAndValues) {
  Spec s = good();
  s.mask = {1, 2, 1, 0, 0, 0, 0, 0};
  EXPECT_TRUE(refused(s, {"text_mask[1] = 2, expected 0 or 1"}));
  s.mask = {1, 0, 1, 0, 0, 0, 0, 0};
  EXPECT_TRUE(refused(s, {"text_mask[2] = 1 after a 0 at 1"}));
  s.mask = {0, 0, 0, 0, 0, 0, 0, 0};
  EXPECT_TRUE(refused(s, {"text_mask: no real token"}));
  s = good();
  s.pad_value = 0.5f;  // upstream's own .pt cache keeps these; an entry must not
  EXPECT_TRUE(refused(s, {"text[3, 0] = 0.5 in a pad row"}));
  s = good();
  s.text_dtype = DType::F32;
  s.pad_value = std::numeric_limits<float>::quiet_NaN();
  EXPECT_TRUE(refused(s, {"text[3, 0] = nan: not finite"}));
}

}  // namespace
}  // namespace wam
