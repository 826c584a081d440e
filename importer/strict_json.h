// JSON as the importer reads it: nlohmann's parser, plus the rejection of duplicate keys at any depth
// (nlohmann silently keeps the last one, which lets two readers of the same file disagree).
#pragma once

#include <nlohmann/json.hpp>
#include <string_view>

namespace wam {

// Parses `text` as one JSON value, at most 64 levels deep. Errors (wam::Error) say "not valid JSON (...)",
// "nested deeper than 64 levels" or name the duplicate key:
// `top_noun` names a top-level key ("tensor name", "field"); nested keys are named with their object's path.
nlohmann::json parse_strict_json(std::string_view text, std::string_view top_noun = "key");

}  // namespace wam
