// The text cache: an instruction's text embeddings, computed once per distinct instruction outside the engine
// (scripts/embed-instructions runs upstream's umt5-xxl; scripts/import-fastwam text --into converts upstream's
// training cache), so that no T5 runs in a call (../shared/specs/pixels.md section 3; docs/run-io.md).
//
// A cache is a directory of entries, one file per prompt, named as upstream names its cache files
// (scripts/precompute_text_embeds.py) with the engine's extension:
//   DIR/<sha256 hex of the prompt's UTF-8>.t5_len<context.text_len>.wan22ti2v5b.safetensors
// where the prompt is the instruction formatted into context.prompt_template (importer/prompt_template.h),
// hashed before the tokenizer's whitespace cleaning, exactly as upstream hashes it. An entry holds
//   text       BF16 or F32 [L, text_dim]  umt5-xxl's output, the rows where text_mask is 0 zeroed
//   text_mask  U8 [L]                     the tokenizer's attention mask: 1 for each real token, then 0s
// and `__metadata__` with `prompt` (the prompt itself) and/or `prompt_sha256` (its hash, for an entry converted
// from an upstream cache file whose prompt was not given), checked against the prompt looked up, plus
// informational strings (`tokenizer`, `encoder_hash`, `converter`, ...).
//
// What a call is fed is what upstream's model sees (FastWAM.encode_prompt, and RobotVideoDataset with cached
// contexts): the embeddings with the pad rows zeroed, as F32 (an exact upcast), and an all-ones mask, because
// upstream attends to the zeroed rows too (their keys carry text_embedding's biases).
//
// Kept out of wam_runtime, in its own library wam_text_cache: it hashes prompts with runtime/sha256.h
// (OpenSSL's libcrypto), which the installed embedding package does not need.
#pragma once

#include <cstdint>
#include <filesystem>
#include <string>
#include <string_view>

#include "base/tensor.h"
#include "graph/model_config.h"
#include "runtime/sha256.h"

namespace wam {

// The text encoder every entry is of: upstream names its cache files by the model it loads the encoder from,
// Wan-AI/Wan2.2-TI2V-5B (its umt5-xxl), reduced to lowercase letters and digits.
inline constexpr const char* kTextEncoderId = "wan22ti2v5b";

// "<sha256_hex(prompt)>.t5_len<text_len>.wan22ti2v5b.safetensors"
std::string text_cache_entry_name(const std::string& prompt, int64_t text_len);

// The prompt of `instruction` for this model: context.prompt_template formatted with it. Throws naming the field
// when the config has no template, and for an empty instruction.
std::string model_prompt(const ModelConfig& config, const std::string& instruction);

struct TextCacheEntry {
  std::string prompt;
  std::filesystem::path path;
  Tensor text;         // F32 [L, text_dim], pad rows zero: what the model is fed
  Tensor text_mask;    // U8 [L], all ones: what the model is fed
  int64_t real_tokens = 0;  // the entry's own text_mask: its count of ones
};

// Reads and validates the entry `file` for `prompt`, for a model of `text_len` rows of `text_dim`: exactly the
// tensors `text` and `text_mask` of the dtypes and shapes above, a mask of 1s then 0s with at least one real
// token, pad rows zero, every value finite, and its metadata's prompt (or prompt_sha256) that of `prompt` (a
// renamed file or a hash collision is an error). Throws wam::Error starting with the file's path.
TextCacheEntry read_text_cache_entry(const std::filesystem::path& file, const std::string& prompt, int64_t text_len,
                                     int64_t text_dim);

// Formats `instruction` (model_prompt), finds its entry in `dir` and reads it. A missing entry is an error that
// names the prompt, the file expected and the two ways to make it.
TextCacheEntry read_text_cache(const ModelConfig& config, const std::string& instruction, const std::filesystem::path& dir);

}  // namespace wam
