#include "importer/name_map.h"

#include <regex>
#include <utility>
#include <vector>

namespace wam {
namespace {

struct Rule {
  std::regex pattern;
  std::string replacement;
};

// Anchored on the expert prefix so that a rule never rewrites a canonical name.
const std::vector<Rule>& diffusers_rules() {
  static const std::vector<Rule> rules = [] {
    const std::string e = R"(^(mixtures\.(?:video|action)\.))";
    const std::string blk = e + R"(blocks\.(\d+)\.)";
    const std::string end = R"((\..*)?$)";
    std::vector<std::pair<std::string, std::string>> text = {
        {blk + R"(attn1\.to_(q|k|v))" + end, "$1blocks.$2.self_attn.$3$4"},
        {blk + R"(attn1\.to_out\.0)" + end, "$1blocks.$2.self_attn.o$3"},
        {blk + R"(attn1\.(norm_q|norm_k))" + end, "$1blocks.$2.self_attn.$3$4"},
        {blk + R"(attn2\.to_(q|k|v))" + end, "$1blocks.$2.cross_attn.$3$4"},
        {blk + R"(attn2\.to_out\.0)" + end, "$1blocks.$2.cross_attn.o$3"},
        {blk + R"(attn2\.(norm_q|norm_k))" + end, "$1blocks.$2.cross_attn.$3$4"},
        {blk + R"(norm2)" + end, "$1blocks.$2.norm3$3"},
        {blk + R"(ffn\.net\.0\.proj)" + end, "$1blocks.$2.ffn.0$3"},
        {blk + R"(ffn\.net\.2)" + end, "$1blocks.$2.ffn.2$3"},
        {blk + R"(scale_shift_table$)", "$1blocks.$2.modulation"},
        {e + R"(condition_embedder\.time_embedder\.linear_1)" + end, "$1time_embedding.0$2"},
        {e + R"(condition_embedder\.time_embedder\.linear_2)" + end, "$1time_embedding.2$2"},
        {e + R"(condition_embedder\.time_proj)" + end, "$1time_projection.1$2"},
        {e + R"(condition_embedder\.text_embedder\.linear_1)" + end, "$1text_embedding.0$2"},
        {e + R"(condition_embedder\.text_embedder\.linear_2)" + end, "$1text_embedding.2$2"},
        {R"(^(mixtures\.video\.)proj_out)" + end, "$1head.head$2"},
        {R"(^(mixtures\.video\.)scale_shift_table$)", "$1head.modulation"},
        {R"(^(mixtures\.action\.)proj_out)" + end, "$1head$2"},
    };
    std::vector<Rule> compiled;
    for (auto& [pattern, replacement] : text) compiled.push_back({std::regex(pattern), replacement});
    return compiled;
  }();
  return rules;
}

}  // namespace

std::string fastwam_canonical_name(const std::string& name) {
  for (const Rule& rule : diffusers_rules())
    if (std::regex_match(name, rule.pattern)) return std::regex_replace(name, rule.pattern, rule.replacement);
  return name;
}

}  // namespace wam
