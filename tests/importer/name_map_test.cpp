#include "importer/name_map.h"

#include <gmock/gmock.h>
#include <gtest/gtest.h>

#include <set>
#include <string>
#include <utility>
#include <vector>

#include "importer/export.h"
#include "importer/safetensors.h"
#include "importer/synth.h"
#include "tests/test_util.h"

namespace wam {
namespace {

// Diffusers (WanTransformer3DModel) module paths inside an expert -> the canonical (Wan / FastWAM) paths,
// as docs/export-format.md lists them. "N" is replaced by a block index.
struct Pair {
  std::string diffusers, canonical;
};

const std::vector<Pair> kBlockRules = {
    {"blocks.N.attn1.to_q", "blocks.N.self_attn.q"},
    {"blocks.N.attn1.to_k", "blocks.N.self_attn.k"},
    {"blocks.N.attn1.to_v", "blocks.N.self_attn.v"},
    {"blocks.N.attn1.to_out.0", "blocks.N.self_attn.o"},
    {"blocks.N.attn1.norm_q", "blocks.N.self_attn.norm_q"},
    {"blocks.N.attn1.norm_k", "blocks.N.self_attn.norm_k"},
    {"blocks.N.attn2.to_q", "blocks.N.cross_attn.q"},
    {"blocks.N.attn2.to_k", "blocks.N.cross_attn.k"},
    {"blocks.N.attn2.to_v", "blocks.N.cross_attn.v"},
    {"blocks.N.attn2.to_out.0", "blocks.N.cross_attn.o"},
    {"blocks.N.attn2.norm_q", "blocks.N.cross_attn.norm_q"},
    {"blocks.N.attn2.norm_k", "blocks.N.cross_attn.norm_k"},
    {"blocks.N.norm2", "blocks.N.norm3"},
    {"blocks.N.ffn.net.0.proj", "blocks.N.ffn.0"},
    {"blocks.N.ffn.net.2", "blocks.N.ffn.2"},
};

const std::vector<Pair> kExpertRules = {
    {"condition_embedder.time_embedder.linear_1", "time_embedding.0"},
    {"condition_embedder.time_embedder.linear_2", "time_embedding.2"},
    {"condition_embedder.time_proj", "time_projection.1"},
    {"condition_embedder.text_embedder.linear_1", "text_embedding.0"},
    {"condition_embedder.text_embedder.linear_2", "text_embedding.2"},
};

std::string with_block(std::string text, const std::string& block) {
  const auto at = text.find("N");
  return at == std::string::npos ? text : text.replace(at, 1, block);
}

TEST(NameMapTest, BlockRulesMapWeightsAndModulePaths) {
  for (const std::string expert : {"mixtures.video.", "mixtures.action."})
    for (const std::string block : {"0", "1", "29"})
      for (const Pair& rule : kBlockRules)
        for (const std::string suffix : {"", ".weight", ".bias"}) {
          const std::string from = expert + with_block(rule.diffusers, block) + suffix;
          EXPECT_EQ(fastwam_canonical_name(from), expert + with_block(rule.canonical, block) + suffix) << from;
        }
}

TEST(NameMapTest, ExpertRulesMapWeightsAndModulePaths) {
  for (const std::string expert : {"mixtures.video.", "mixtures.action."})
    for (const Pair& rule : kExpertRules)
      for (const std::string suffix : {"", ".weight", ".bias"}) {
        const std::string from = expert + rule.diffusers + suffix;
        EXPECT_EQ(fastwam_canonical_name(from), expert + rule.canonical + suffix) << from;
      }
}

TEST(NameMapTest, BlockScaleShiftTableIsModulation) {
  EXPECT_EQ(fastwam_canonical_name("mixtures.video.blocks.0.scale_shift_table"), "mixtures.video.blocks.0.modulation");
  EXPECT_EQ(fastwam_canonical_name("mixtures.action.blocks.12.scale_shift_table"), "mixtures.action.blocks.12.modulation");
}

TEST(NameMapTest, ProjOutDependsOnTheExpert) {
  // The video head is Wan's Head (head.head + head.modulation); the action head is a plain Linear.
  EXPECT_EQ(fastwam_canonical_name("mixtures.video.proj_out.weight"), "mixtures.video.head.head.weight");
  EXPECT_EQ(fastwam_canonical_name("mixtures.video.proj_out.bias"), "mixtures.video.head.head.bias");
  EXPECT_EQ(fastwam_canonical_name("mixtures.video.proj_out"), "mixtures.video.head.head");
  EXPECT_EQ(fastwam_canonical_name("mixtures.video.scale_shift_table"), "mixtures.video.head.modulation");
  EXPECT_EQ(fastwam_canonical_name("mixtures.action.proj_out.weight"), "mixtures.action.head.weight");
  EXPECT_EQ(fastwam_canonical_name("mixtures.action.proj_out.bias"), "mixtures.action.head.bias");
  EXPECT_EQ(fastwam_canonical_name("mixtures.action.proj_out"), "mixtures.action.head");
  // The action expert has no head modulation: nothing to map it to.
  EXPECT_EQ(fastwam_canonical_name("mixtures.action.scale_shift_table"), "mixtures.action.scale_shift_table");
}

TEST(NameMapTest, LeavesLookalikesAndUnprefixedNamesAlone) {
  for (const std::string name : {
           // Not inside an expert prefix.
           "blocks.0.attn1.to_q.weight", "transformer.blocks.0.attn1.to_q.weight", "proj_out.weight",
           "scale_shift_table", "mixtures.other.blocks.0.attn1.to_q.weight", "xmixtures.video.proj_out.weight",
           // A rule's name as a prefix of a longer component.
           "mixtures.video.blocks.0.attn1.to_qkv.weight", "mixtures.video.blocks.0.norm22.weight",
           "mixtures.video.blocks.0.attn3.to_q.weight", "mixtures.action.condition_embedder.time_projector.weight",
           "mixtures.video.proj_outer.weight", "mixtures.video.blocks.x.attn1.to_q.weight",
           "mixtures.video.blocks.0.scale_shift_table.weight", "mixtures.video.blocks.0.ffn.net.1.weight",
           // Scheduler names that happen to share a component with a rule.
           "encoder.layers.0.norm2.weight", "encoder.layers.0.self_attn.out_proj.weight", ""}) {
    EXPECT_EQ(fastwam_canonical_name(name), name) << name;
  }
}

TEST(NameMapTest, CanonicalNamesOfATinyExportAreUnchanged) {
  testing::TempDir dir;
  synthesize_export(dir / "export", SynthOptions{});
  const Export ex = load_export(dir / "export");
  std::set<std::string> names;
  const ModelGraphs student = ex.student_graphs(), teacher = ex.teacher_graphs();
  for (const ModelGraphs* graphs : {&student, &teacher})
    for (const Graph* g : {&graphs->prologue, &graphs->step, &graphs->scheduler})
      for (ValueId id : g->weights()) names.insert(g->value(id).name);
  // The names as written in the files too (the adapter's without its PEFT prefix).
  for (const std::string& name : WeightStore::open_file(dir / "export" / "model.safetensors").names()) names.insert(name);
  const std::string peft = "base_model.model.";
  const SafetensorsFile adapter = SafetensorsFile::open(dir / "export" / "adapter" / "adapter_model.safetensors");
  for (const auto& e : adapter.entries()) {
    ASSERT_EQ(e.name.rfind(peft, 0), 0u) << e.name;
    names.insert(e.name.substr(peft.size()));
  }
  ASSERT_GT(names.size(), 100u);
  size_t modules = 0;
  for (const std::string& name : names) {
    EXPECT_EQ(fastwam_canonical_name(name), name);
    // And the module path (".weight" / ".bias" dropped), as the adapter's resolution uses it.
    for (const std::string suffix : {".weight", ".bias"})
      if (name.size() > suffix.size() && name.compare(name.size() - suffix.size(), suffix.size(), suffix) == 0) {
        const std::string module = name.substr(0, name.size() - suffix.size());
        EXPECT_EQ(fastwam_canonical_name(module), module);
        ++modules;
      }
  }
  EXPECT_GT(modules, 100u);
}

// --- motus ---------------------------------------------------------------------------------------------

TEST(MotusNames, CanonicalNamesAreWeights) {
  for (const char* name : {"video_model.wan_model.blocks.3.self_attn.q.weight", "action_expert.blocks.0.wan_action_qkv",
                           "und_expert.vlm_adapter.4.bias", "action_expert.input_encoder.pos_embedding"}) {
    const MotusName m = motus_name(name);
    EXPECT_EQ(m.kind, MotusName::Kind::weight) << name;
    EXPECT_EQ(m.canonical, name);
    EXPECT_EQ(m.rule, "");
  }
  // An unknown name is a weight too: the export's checks then list it as unused (never silently dropped).
  EXPECT_EQ(motus_name("mystery.weight").kind, MotusName::Kind::weight);
}

TEST(MotusNames, ModuleHandlesAreAliasesOfTheExperts) {
  const std::pair<const char*, const char*> cases[] = {
      {"video_module.video_model.wan_model.head.head.bias", "video_model.wan_model.head.head.bias"},
      {"action_module.video_model.wan_model.blocks.1.norm3.weight", "video_model.wan_model.blocks.1.norm3.weight"},
      {"action_module.action_expert.registers", "action_expert.registers"},
      {"und_module.und_expert.blocks.2.wan_und_qkv", "und_expert.blocks.2.wan_und_qkv"},
  };
  for (const auto& [name, canonical] : cases) {
    const MotusName m = motus_name(name);
    EXPECT_EQ(m.kind, MotusName::Kind::alias) << name;
    EXPECT_EQ(m.canonical, canonical);
    EXPECT_THAT(m.rule, ::testing::HasSubstr("a module's handle on"));
  }
}

TEST(MotusNames, TheVlmAndTheForksEmbeddingsAreIgnored) {
  for (const char* name : {"vlm_model.model.language_model.layers.0.mlp.up_proj.weight", "und_module.vlm_model.lm_head.weight",
                           "action_module.vlm_model.visual.patch_embed.proj.weight"}) {
    const MotusName m = motus_name(name);
    EXPECT_EQ(m.kind, MotusName::Kind::ignored) << name;
    EXPECT_THAT(m.rule, ::testing::HasSubstr("the VLM, Qwen3-VL"));
  }
  for (const char* name : {"pipeline_chunk_embedding.weight", "action_expert.pipeline_stage_embedding.weight"}) {
    const MotusName m = motus_name(name);
    EXPECT_EQ(m.kind, MotusName::Kind::ignored) << name;
    EXPECT_THAT(m.rule, ::testing::HasSubstr("extended-horizon embeddings"));
  }
  // Near misses stay weights.
  for (const char* name : {"my_vlm_model.weight", "action_expert.pipeline_chunk_embedding.bias", "xpipeline_stage_embedding.weight"})
    EXPECT_EQ(motus_name(name).kind, MotusName::Kind::weight) << name;
}

}  // namespace
}  // namespace wam
