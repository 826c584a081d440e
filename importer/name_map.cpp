#include "importer/name_map.h"

#include <regex>

#include "base/error.h"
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

MotusName motus_name(const std::string& name) {
  // Each module's handle on an expert, in the order Motus registers them (VideoModule, UndModule, ActionModule).
  static const std::pair<const char*, const char*> kAliases[] = {
      {"video_module.video_model.", "video_model."},
      {"und_module.und_expert.", "und_expert."},
      {"action_module.action_expert.", "action_expert."},
      {"action_module.video_model.", "video_model."},
  };
  static const char* kVlm[] = {"vlm_model.", "und_module.vlm_model.", "action_module.vlm_model."};
  auto starts = [&](const std::string& prefix) { return name.compare(0, prefix.size(), prefix) == 0; };
  for (const auto& [alias, canonical] : kAliases)
    if (starts(alias))
      return {MotusName::Kind::alias, canonical + name.substr(std::string(alias).size()),
              cat(alias, "* (a module's handle on ", canonical, "*: the same parameters)")};
  for (const char* vlm : kVlm)
    if (starts(vlm))
      return {MotusName::Kind::ignored, "", cat(vlm, "* (the VLM, Qwen3-VL: not run by the engine, whose vlm_features input is its output)")};
  for (const char* embedding : {"pipeline_chunk_embedding.weight", "pipeline_stage_embedding.weight"}) {
    const std::string e = embedding;
    if (name == e || (name.size() > e.size() && name.compare(name.size() - e.size() - 1, e.size() + 1, "." + e) == 0))
      return {MotusName::Kind::ignored, "",
              cat("*", e, " (the RoboTwin fork's extended-horizon embeddings: zero-initialized, used only by its opt-in pipeline mode)")};
  }
  return {MotusName::Kind::weight, name, ""};
}

std::string fastwam_canonical_name(const std::string& name) {
  for (const Rule& rule : diffusers_rules())
    if (std::regex_match(name, rule.pattern)) return std::regex_replace(name, rule.pattern, rule.replacement);
  return name;
}

}  // namespace wam
