#include "importer/strict_json.h"

#include <set>
#include <string>
#include <vector>

#include "base/error.h"

namespace wam {
namespace {

using nlohmann::json;

std::string in_quotes(std::string_view text) { return cat('"', text, '"'); }

// No file the engine reads nests past a handful of levels (a bundle manifest: 8). The cap keeps the
// recursive parts of nlohmann (dump() in error messages, copies) off a hostile file's depth, which would
// overflow the stack, and bounds the key paths kept per level below (quadratic in the depth otherwise).
constexpr int kMaxDepth = 64;

}  // namespace

// Parses `text` as one JSON value, rejecting duplicate keys at any depth: nlohmann would silently keep the
// last one, which lets two readers of the same file disagree. `top_noun` names a top-level key in messages
// ("tensor name"); nested keys are named with the key path that leads to their object.
nlohmann::json parse_strict_json(std::string_view text, std::string_view top_noun) {
  struct Frame {
    std::set<std::string> keys;
    std::string path;  // e.g. "weight" or "weight_map"; empty for the top-level object
    std::string last_key;
  };
  std::vector<Frame> frames;
  // Arrays push no frame, but an object inside an array must still know where it sits for messages.
  json::parser_callback_t callback = [&](int depth, json::parse_event_t event, json& parsed) {
    switch (event) {
      case json::parse_event_t::array_start:
        if (depth >= kMaxDepth) fail("nested deeper than ", kMaxDepth, " levels");
        break;
      case json::parse_event_t::object_start: {
        if (depth >= kMaxDepth) fail("nested deeper than ", kMaxDepth, " levels");
        std::string path;
        if (!frames.empty())
          path =
              frames.back().path.empty() ? frames.back().last_key : frames.back().path + "." + frames.back().last_key;
        frames.push_back({{}, std::move(path), {}});
        break;
      }
      case json::parse_event_t::object_end:
        frames.pop_back();
        break;
      case json::parse_event_t::key: {
        Frame& frame = frames.back();
        std::string key = parsed.get<std::string>();
        if (!frame.keys.insert(key).second) {
          if (frames.size() == 1) fail("duplicate ", top_noun, " ", in_quotes(key));
          fail("duplicate key ", in_quotes(key), " in object ", in_quotes(frame.path));
        }
        frame.last_key = std::move(key);
        break;
      }
      default:
        break;
    }
    return true;
  };
  try {
    return json::parse(text.begin(), text.end(), callback);
  } catch (const json::exception& e) {
    fail("not valid JSON (", e.what(), ")");
  }
}

}  // namespace wam
