// JSON as the importer reads it (importer/strict_json.h): duplicate keys at any depth are errors naming the key
// and its object (nlohmann alone keeps the last one, so two readers could disagree), and so is nesting past 64
// levels (the recursive parts of nlohmann would overflow the stack on a hostile file's depth).
#include <gtest/gtest.h>

#include <string>

#include "importer/config.h"
#include "importer/strict_json.h"
#include "tests/test_util.h"

namespace wam {
namespace {

using testing::throws_with;

std::string nested(int depth) {
  std::string text(size_t(depth), '[');
  text.append(size_t(depth), ']');
  return text;
}

TEST(StrictJson, DuplicateKeysAreErrorsAtAnyDepth) {
  EXPECT_TRUE(throws_with([] { parse_strict_json(R"({"a": 1, "a": 2})", "field"); }, {"duplicate field \"a\""}));
  EXPECT_TRUE(throws_with([] { parse_strict_json(R"({"x": {"b": 1, "b": 1}})", "field"); }, {"duplicate key \"b\" in object \"x\""}));
  EXPECT_TRUE(throws_with([] { parse_strict_json(R"({"x": {"y": [{"c": 1, "c": 2}]}})", "field"); },
                          {"duplicate key \"c\" in object \"x.y\""}));
  // The same key in sibling objects is no duplicate.
  EXPECT_NO_THROW(parse_strict_json(R"({"x": {"a": 1}, "y": {"a": 1}, "z": [{"a": 1}, {"a": 2}]})", "field"));
}

TEST(StrictJson, NestingIsCappedAt64Levels) {
  EXPECT_NO_THROW(parse_strict_json(nested(64)));
  EXPECT_TRUE(throws_with([] { parse_strict_json(nested(65)); }, {"nested deeper than 64 levels"}));
  std::string objects;
  for (int i = 0; i < 65; ++i) objects += "{\"a\":";
  objects += "1";
  objects.append(65, '}');
  EXPECT_TRUE(throws_with([&] { parse_strict_json(objects); }, {"nested deeper than 64 levels"}));
  const std::string deep = nested(1000000);
  EXPECT_TRUE(throws_with([&] { parse_strict_json(deep); }, {"nested deeper than 64 levels"}));
}

TEST(StrictJson, ConfigWithADuplicateFieldNamesIt) {
  EXPECT_TRUE(throws_with([] { parse_config(R"({"format": "anystep-wam-export", "format": "x"})", "config.json"); },
                          {"config.json: ", "duplicate field \"format\""}));
  EXPECT_TRUE(throws_with([] { parse_config(R"({"video": {"eps": 1, "eps": 2}})", "config.json"); },
                          {"config.json: ", "duplicate key \"eps\" in object \"video\""}));
}

}  // namespace
}  // namespace wam
