#include "importer/prompt_template.h"

#include "base/error.h"

namespace wam {
namespace {

// Formats `tmpl`, or only checks it when `task` is null. One pass, as Python's MarkupIterator reads a format
// string: literal text, `{{` / `}}` escapes, and replacement fields up to their matching `}` (a field's format
// spec may nest braces in Python, so the field shown in an error is the whole brace-balanced one).
std::string expand(const std::string& tmpl, const std::string* task) {
  std::string out;
  bool has_task = false;
  for (size_t i = 0; i < tmpl.size(); ++i) {
    const char ch = tmpl[i];
    if (ch == '}') {
      if (i + 1 < tmpl.size() && tmpl[i + 1] == '}') {
        out += '}';
        ++i;
        continue;
      }
      fail("a single '}' at offset ", i, " (write '}}' for a literal brace)");
    }
    if (ch != '{') {
      out += ch;
      continue;
    }
    if (i + 1 < tmpl.size() && tmpl[i + 1] == '{') {
      out += '{';
      ++i;
      continue;
    }
    size_t end = i + 1;
    for (int depth = 1; end < tmpl.size(); ++end) {
      if (tmpl[end] == '{') ++depth;
      if (tmpl[end] == '}' && --depth == 0) break;
    }
    if (end >= tmpl.size()) fail("the '{' at offset ", i, " has no closing '}' (write '{{' for a literal brace)");
    const std::string field = tmpl.substr(i + 1, end - i - 1);
    if (field != "task")
      fail("field {", field, "} at offset ", i, " is not {task}, the only field (the instruction); write '{{' and '}}' for literal braces");
    has_task = true;
    if (task) out += *task;
    i = end;
  }
  if (!has_task) fail("no {task} field, so the instruction would not be in the prompt");
  return out;
}

}  // namespace

void check_prompt_template(const std::string& tmpl) { expand(tmpl, nullptr); }

std::string format_prompt(const std::string& tmpl, const std::string& task) { return expand(tmpl, &task); }

}  // namespace wam
