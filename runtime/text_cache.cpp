#include "runtime/text_cache.h"

#include <cmath>
#include <set>

#include "base/error.h"
#include "importer/prompt_template.h"
#include "importer/safetensors.h"

namespace wam {
namespace {

namespace fs = std::filesystem;

// A string as a POSIX shell reads it back as one word: the commands an error suggests can be pasted.
std::string shell_word(const std::string& s) {
  std::string out = "'";
  for (char ch : s) out += ch == '\'' ? std::string("'\\''") : std::string(1, ch);
  return out + "'";
}

// A prompt in an error message: quoted, and cut when long (an instruction can be a paragraph).
std::string shown(const std::string& s) {
  return "\"" + (s.size() > 160 ? s.substr(0, 157) + "..." : s) + "\"";
}

}  // namespace

std::string text_cache_entry_name(const std::string& prompt, int64_t text_len) {
  return cat(sha256_hex(prompt), ".t5_len", text_len, ".", kTextEncoderId, ".safetensors");
}

std::string model_prompt(const ModelConfig& config, const std::string& instruction) {
  if (instruction.empty()) fail("--instruction: empty (the task in words, e.g. \"put the red block in the basket\")");
  if (config.prompt_template.empty())
    fail("--instruction: this model's config has no context.prompt_template, the text an instruction is formatted into "
         "(an export from before the field: add upstream's \"", kFastWamPromptTemplate,
         "\" to its config.json, or import it again with scripts/import-fastwam, and convert it again)");
  return format_prompt(config.prompt_template, instruction);
}

TextCacheEntry read_text_cache_entry(const fs::path& file, const std::string& prompt, int64_t text_len, int64_t text_dim) {
  const SafetensorsFile f = SafetensorsFile::open(file);
  return with_context(file.string(), [&] {
    for (const SafetensorsEntry& e : f.entries())
      if (e.name != "text" && e.name != "text_mask")
        fail("tensor '", e.name, "': not part of a text-cache entry (expected exactly text and text_mask)");
    for (const char* name : {"text", "text_mask"})
      if (!f.contains(name)) fail("missing tensor '", name, "' (a text-cache entry holds text and text_mask)");

    // The metadata first: an entry for another prompt is the likelier mistake, and its shapes may even fit.
    const std::string hash = sha256_hex(prompt);
    const auto& meta = f.metadata();
    const auto stored_prompt = meta.find("prompt"), stored_hash = meta.find("prompt_sha256");
    if (stored_prompt == meta.end() && stored_hash == meta.end())
      fail("no prompt and no prompt_sha256 in __metadata__, so nothing says which prompt the entry is of");
    if (stored_hash != meta.end() && stored_hash->second != hash)
      fail("__metadata__ prompt_sha256 is ", stored_hash->second, ", but the prompt ", shown(prompt), " hashes to ", hash,
           " (a renamed file?)");
    if (stored_prompt != meta.end() && stored_prompt->second != prompt)
      fail("the entry is of the prompt ", shown(stored_prompt->second), ", not ", shown(prompt),
           " (a renamed file, or a hash collision)");

    const SafetensorsEntry& te = f.entry("text");
    if (te.dtype != DType::BF16 && te.dtype != DType::F32) fail("text: dtype ", dtype_name(te.dtype), ", expected BF16 or F32");
    if (te.shape != Shape{text_len, text_dim})
      fail("text: shape ", shape_str(te.shape), ", but this model needs ", shape_str({text_len, text_dim}),
           " (context.text_len x text_dim): an entry for another model");
    const SafetensorsEntry& me = f.entry("text_mask");
    if (me.dtype != DType::U8) fail("text_mask: dtype ", dtype_name(me.dtype), ", expected U8 (the tokenizer's mask)");
    if (me.shape != Shape{text_len}) fail("text_mask: shape ", shape_str(me.shape), ", expected ", shape_str({text_len}));

    // The tokenizer's mask is its real tokens (at least the end-of-sequence token) then padding.
    const Tensor mask = f.tensor("text_mask");
    const uint8_t* m = mask.data_as<uint8_t>();
    int64_t real = 0;
    for (int64_t i = 0; i < text_len; ++i) {
      if (m[i] > 1) fail("text_mask[", i, "] = ", int(m[i]), ", expected 0 or 1");
      if (m[i] == 1 && i != real) fail("text_mask[", i, "] = 1 after a 0 at ", real, ": a tokenizer mask is 1s then 0s");
      real += m[i];
    }
    if (real == 0) fail("text_mask: no real token (a tokenized prompt has at least its end-of-sequence token)");

    TextCacheEntry entry;
    entry.prompt = prompt;
    entry.path = file;
    entry.real_tokens = real;
    entry.text = Tensor::from_f32({text_len, text_dim}, f.tensor("text").to_f32());  // BF16 -> F32 is exact
    const float* t = entry.text.data_as<float>();
    for (int64_t row = 0; row < text_len; ++row)
      for (int64_t col = 0; col < text_dim; ++col) {
        const float v = t[row * text_dim + col];
        if (!std::isfinite(v)) fail("text[", row, ", ", col, "] = ", v, ": not finite");
        if (row >= real && v != 0.0f)
          fail("text[", row, ", ", col, "] = ", v, " in a pad row (text_mask 0): an entry's pad rows are zeroed, as the model sees them");
      }
    entry.text_mask = Tensor::zeros(DType::U8, {text_len});
    uint8_t* ones = entry.text_mask.mutable_data_as<uint8_t>();
    for (int64_t i = 0; i < text_len; ++i) ones[i] = 1;  // upstream attends to every row, the zeroed ones too
    return entry;
  });
}

TextCacheEntry read_text_cache(const ModelConfig& config, const std::string& instruction, const fs::path& dir) {
  const std::string prompt = model_prompt(config, instruction);
  std::error_code ec;
  if (!fs::exists(dir, ec)) fail(dir.string(), ": no such directory (the text cache)");
  if (!fs::is_directory(dir, ec)) fail(dir.string(), ": not a directory (the text cache is a directory of entries)");
  const std::string name = text_cache_entry_name(prompt, config.text_len);
  const fs::path file = dir / name;
  if (!fs::exists(file, ec)) {
    const std::string upstream = name.substr(0, name.size() - std::string(".safetensors").size()) + ".pt";
    // The scripts' defaults are the release's 128 x 4096; other sizes are spelt out.
    const std::string len = config.text_len == 128 ? "" : cat(" --text-len ", config.text_len);
    const std::string dim = config.action.text_dim == 4096 ? "" : cat(" --text-dim ", config.action.text_dim);
    const std::string tmpl = config.prompt_template == kFastWamPromptTemplate ? "" : " --template " + shell_word(config.prompt_template);
    fail(dir.string(), ": no entry for the prompt ", shown(prompt), " (expected ", name, "); compute it with "
         "scripts/embed-instructions --into ", shell_word(dir.string()), " --instruction ", shell_word(instruction), tmpl, len,
         " ..., or convert upstream's cache file ", upstream, " with scripts/import-fastwam text ", upstream, " --into ",
         shell_word(dir.string()), len, dim);
  }
  return read_text_cache_entry(file, prompt, config.text_len, config.action.text_dim);
}

}  // namespace wam
