// The instruction's prompt template (config.json `context.prompt_template`, docs/export-format.md): the text an
// instruction is formatted into before its text embeddings are looked up, with Python's str.format semantics
// because upstream formats it so (FastWAM: `DEFAULT_PROMPT.format(task=instruction)`), restricted to the one
// field upstream fills:
//   - `{task}` is replaced by the instruction, as given (not re-read as a template); it must occur at least once;
//   - `{{` and `}}` are a literal `{` and `}`;
//   - any other field (`{}`, `{0}`, `{name}`, `{task!r}`, `{task:>8}`, `{task.x}`) is an error naming it, and so
//     is a `{` without its `}` or a single `}` (Python raises for each of these, or for the conversions and
//     specs, formats differently than the plain substitution every upstream prompt uses).
#pragma once

#include <string>

namespace wam {

// FastWAM's prompt (src/fastwam/datasets/lerobot/robot_video_dataset.py, DEFAULT_PROMPT), used by its deployment
// scripts and its text-embedding cache alike; `wam synth` and scripts/import-fastwam write it.
inline constexpr const char* kFastWamPromptTemplate =
    "A video recorded from a robot's point of view executing the following instruction: {task}";

// Throws wam::Error (the caller adds where the template came from) unless `tmpl` follows the rules above.
void check_prompt_template(const std::string& tmpl);

// `tmpl` with every `{task}` replaced by `task` and `{{`, `}}` unescaped; throws as check_prompt_template.
std::string format_prompt(const std::string& tmpl, const std::string& task);

}  // namespace wam
