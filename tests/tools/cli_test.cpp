// The `wam` command line end to end: the real binary (WAM_CLI) is run with its output and exit code captured.
// Every failure a user can cause must exit 1 with one line "wam: error: ..." on stderr naming what is wrong.
#include <gtest/gtest.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <sstream>
#include <string>
#include <vector>

#include <sys/wait.h>
#include <unistd.h>

#include "importer/safetensors.h"
#include "runtime/image_file.h"
#include "tests/safetensors_util.h"
#include "tests/test_util.h"
#include "tests/tools/cli_fixture.h"
#include "tests/tools/run_wam.h"
#include "tests/wan_vae_checkpoint.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using nlohmann::json;

using Result = testing::WamResult;
using testing::read_text_file;

class Cli : public testing::CliFixture {};

TEST_F(Cli, SynthThenInspectJson) {
  const Result r = wam({"inspect", model().string(), "--json"});
  ASSERT_EQ(r.code, 0) << r;
  const json j = json::parse(r.out);
  EXPECT_EQ(j["kind"], "export");
  EXPECT_EQ(j["family"], "fastwam");
  EXPECT_EQ(j["path"], model().string());
  EXPECT_EQ(j["lora"]["applied"], 23);  // 2 layers x (4 self + 4 cross + 2 ffn) + time_embedding.{0,2} + time_projection.1
  EXPECT_EQ(j["lora"]["expected"], 23);
  EXPECT_EQ(j["lora"]["rank"], 4);
  EXPECT_GT(j["parameters"]["action"].get<int64_t>(), 0);
  EXPECT_GT(j["parameters"]["video"].get<int64_t>(), 0);
  EXPECT_GT(j["parameters"]["lora"].get<int64_t>(), 0);
  EXPECT_GT(j["parameters"]["scheduler"].get<int64_t>(), 0);
  int64_t parts = 0;
  for (const auto& [name, count] : j["parameters"].items())
    if (name != "total") parts += count.get<int64_t>();
  EXPECT_EQ(j["parameters"]["total"].get<int64_t>(), parts);
  EXPECT_EQ(j["budgets"], json::parse("[1, 2, 3, 4, 5, 6, 7, 8, 9, 10]"));
  for (const char* g : {"prologue", "step", "scheduler"}) EXPECT_GT(j["graphs"][g]["nodes"].get<int64_t>(), 0) << g;
  EXPECT_EQ(j["graphs"]["step"]["outputs"], 2);
  EXPECT_EQ(j["graphs"]["scheduler"]["outputs"], 2);
}

TEST_F(Cli, InspectTextAndSafetensorsFile) {
  const Result r = wam({"inspect", model().string()});
  ASSERT_EQ(r.code, 0) << r;
  EXPECT_NE(r.out.find("fastwam export"), std::string::npos) << r;
  EXPECT_NE(r.out.find("23 of 23 target projections adapted"), std::string::npos) << r;
  const Result f = wam({"inspect", (model() / "scheduler.safetensors").string(), "--json"});
  ASSERT_EQ(f.code, 0) << f;
  const json j = json::parse(f.out);
  EXPECT_EQ(j["kind"], "safetensors");
  EXPECT_GT(j["tensors"].size(), 0u);
}

TEST_F(Cli, InspectGraphText) {
  const Result r = wam({"inspect", model().string(), "--graph", "step"});
  ASSERT_EQ(r.code, 0) << r;
  EXPECT_EQ(r.out.rfind("graph step: ", 0), 0u) << r;
  EXPECT_NE(r.out.find("  input    "), std::string::npos);
  EXPECT_NE(r.out.find(" x F32[8, 14]"), std::string::npos) << r;
  EXPECT_NE(r.out.find("  output   velocity = %"), std::string::npos);
  EXPECT_NE(r.out.find("  output   hidden = %"), std::string::npos);
  EXPECT_NE(r.out.find(":lora_add"), std::string::npos) << "the student step carries the adapters";
  EXPECT_NE(r.out.find("interval_embedding"), std::string::npos);
  const Result t = wam({"inspect", model().string(), "--graph", "teacher-step"});
  ASSERT_EQ(t.code, 0) << t;
  EXPECT_EQ(t.out.find(":lora_add"), std::string::npos);
  EXPECT_EQ(t.out.find("interval_embedding"), std::string::npos);
  EXPECT_TRUE(fails_with({"inspect", model().string(), "--graph", "bogus"}, {"--graph", "'bogus'"}));
}

TEST_F(Cli, InspectGraphDot) {
  const Result r = wam({"inspect", model().string(), "--graph", "step", "--dot"});
  ASSERT_EQ(r.code, 0) << r;
  EXPECT_EQ(r.out.rfind("digraph \"step\" {", 0), 0u) << r.out.substr(0, 200);
  int depth = 0;
  bool quoted = false, negative = false;
  for (size_t i = 0; i < r.out.size(); ++i) {
    const char ch = r.out[i];
    if (quoted) {
      if (ch == '\\') ++i;
      else if (ch == '"') quoted = false;
      continue;
    }
    if (ch == '"') quoted = true;
    if (ch == '{') ++depth;
    if (ch == '}') negative = negative || --depth < 0;
  }
  EXPECT_FALSE(quoted);
  EXPECT_FALSE(negative);
  EXPECT_EQ(depth, 0);
  EXPECT_EQ(r.out.substr(r.out.size() - 2), "}\n");
  // One box per node: as many as the text listing has node lines.
  const Result text = wam({"inspect", model().string(), "--graph", "step"});
  size_t boxes = 0, nodes = 0;
  for (size_t at = r.out.find("shape=box"); at != std::string::npos; at = r.out.find("shape=box", at + 1)) ++boxes;
  std::istringstream lines(text.out);
  std::string line;
  while (std::getline(lines, line)) nodes += line.rfind("  %", 0) == 0;
  EXPECT_GT(nodes, 0u);
  EXPECT_EQ(boxes, nodes);
}

TEST_F(Cli, RunWritesOutputsAndGeneratedInputs) {
  const fs::path out = tmp / "out.safetensors";
  const Result r = wam({"run", model().string(), "--policy", "fixed:4", "-o", out.string()});
  ASSERT_EQ(r.code, 0) << r;
  EXPECT_NE(r.out.find("fixed:4: budget 4, 4 denoiser evaluations"), std::string::npos) << r;
  const SafetensorsFile f = SafetensorsFile::open(out);
  for (const char* name : {"action", "action_normalized", "preview"}) {
    ASSERT_TRUE(f.contains(name)) << name;
    EXPECT_EQ(f.entry(name).dtype, DType::F32) << name;
    EXPECT_EQ(f.entry(name).shape, (Shape{8, 14})) << name;
    for (float v : f.tensor(name).to_f32()) ASSERT_TRUE(std::isfinite(v)) << name;
  }
  ASSERT_TRUE(f.contains("budget"));
  EXPECT_EQ(f.entry("budget").dtype, DType::I32);
  EXPECT_EQ(f.entry("budget").shape, (Shape{1}));
  EXPECT_EQ(f.tensor("budget").data_as<int32_t>()[0], 4);
  // The generated inputs, so that the run can be reproduced.
  EXPECT_EQ(f.entry("noise").shape, (Shape{8, 14}));
  EXPECT_EQ(f.entry("text").shape, (Shape{8, 32}));
  EXPECT_EQ(f.entry("state").shape, (Shape{14}));
  EXPECT_EQ(f.entry("obs_latent").shape, (Shape{8, 1, 4, 6}));
  EXPECT_EQ(f.entries().size(), 7u + 4u);  // the outputs (docs/run-io.md) and the four generated inputs
  EXPECT_EQ(f.tensor("evaluations").data_as<int32_t>()[0], 4);
  EXPECT_EQ(f.metadata().at("policy"), "fixed:4");
  EXPECT_EQ(f.metadata().at("seed"), "0");
  // Budgets 1 and 4 differ; the preview is the same (it does not depend on the budget).
  const fs::path one = tmp / "one.safetensors";
  ASSERT_EQ(wam({"run", model().string(), "--policy", "fixed:1", "-o", one.string()}).code, 0);
  const SafetensorsFile g = SafetensorsFile::open(one);
  EXPECT_EQ(g.tensor("preview").to_f32(), f.tensor("preview").to_f32());
  EXPECT_EQ(g.tensor("action_normalized").to_f32(), g.tensor("preview").to_f32());
  EXPECT_NE(g.tensor("action_normalized").to_f32(), f.tensor("action_normalized").to_f32());
}

TEST_F(Cli, RunReproducesFromItsOwnOutput) {
  const fs::path out = tmp / "out.safetensors", again = tmp / "again.safetensors";
  ASSERT_EQ(wam({"run", model().string(), "--policy", "fixed:4", "--seed", "5", "-o", out.string()}).code, 0);
  const Result r = wam({"run", model().string(), "--inputs", out.string(), "-o", again.string(), "--policy", "fixed:4"});
  ASSERT_EQ(r.code, 0) << r;
  const SafetensorsFile a = SafetensorsFile::open(out), b = SafetensorsFile::open(again);
  for (const char* name : {"action", "action_normalized", "preview"}) {
    const Tensor x = a.tensor(name), y = b.tensor(name);
    ASSERT_EQ(x.nbytes(), y.nbytes()) << name;
    EXPECT_EQ(std::memcmp(x.data(), y.data(), x.nbytes()), 0) << name << " differs";
  }
  // Nothing was generated the second time: every input came from the file.
  EXPECT_FALSE(b.contains("noise"));
  EXPECT_EQ(b.entries().size(), 7u);
  // A different seed without --inputs gives a different action.
  const fs::path other = tmp / "other.safetensors";
  ASSERT_EQ(wam({"run", model().string(), "--policy", "fixed:4", "--seed", "6", "-o", other.string()}).code, 0);
  EXPECT_NE(SafetensorsFile::open(other).tensor("action").to_f32(), a.tensor("action").to_f32());
}

TEST_F(Cli, RunJson) {
  const fs::path out = tmp / "out.safetensors";
  const Result r = wam({"run", model().string(), "--policy", "fixed:4", "-o", out.string(), "--json"});
  ASSERT_EQ(r.code, 0) << r;
  const json j = json::parse(r.out);
  EXPECT_EQ(j["evaluations"], 4);
  EXPECT_EQ(j["budget"], 4);
  EXPECT_EQ(j["policy"], "fixed:4");
  EXPECT_EQ(j["executor"], "reference");
  EXPECT_EQ(j["generated_inputs"], json::parse(R"(["noise", "obs_latent", "state", "text"])"));
  const Result seven = wam({"run", model().string(), "--policy", "fixed:7", "-o", out.string(), "--json"});
  ASSERT_EQ(seven.code, 0) << seven;
  EXPECT_EQ(json::parse(seven.out)["evaluations"], 7);
}

// ---- errors ----

TEST_F(Cli, InspectMissingPath) {
  const std::string missing = (tmp / "nope").string();
  EXPECT_TRUE(fails_with({"inspect", missing}, {missing, "no such file or directory"}));
  EXPECT_TRUE(fails_with({"inspect", missing, "--json"}, {missing}));
}

TEST_F(Cli, InspectTruncatedSafetensors) {
  const std::string bytes = read_text_file(model() / "scheduler.safetensors");
  ASSERT_GT(bytes.size(), 100u);
  const fs::path cut = tmp / "cut.safetensors";
  std::ofstream(cut, std::ios::binary) << bytes.substr(0, bytes.size() - 17);
  EXPECT_TRUE(fails_with({"inspect", cut.string()}, {cut.string()}));
  EXPECT_TRUE(fails_with({"inspect", cut.string(), "--json"}, {cut.string()}));
  const fs::path header = tmp / "header.safetensors";
  std::ofstream(header, std::ios::binary) << bytes.substr(0, 5);
  EXPECT_TRUE(fails_with({"inspect", header.string()}, {header.string()}));
}

TEST_F(Cli, InspectDirectoryWithoutConfig) {
  const fs::path dir = tmp / "empty";
  fs::create_directory(dir);
  EXPECT_TRUE(fails_with({"inspect", dir.string()}, {(dir / "config.json").string(), "missing"}));
  EXPECT_TRUE(fails_with({"inspect", dir.string(), "--graph", "step"}, {(dir / "config.json").string()}));
  EXPECT_TRUE(fails_with({"run", dir.string(), "-o", (tmp / "o.safetensors").string()}, {(dir / "config.json").string()}));
  EXPECT_FALSE(fs::exists(tmp / "o.safetensors"));
}

TEST_F(Cli, SynthRefusesANonEmptyDirectory) {
  const fs::path dir = tmp / "full";
  fs::create_directory(dir);
  std::ofstream(dir / "keep.txt") << "precious";
  EXPECT_TRUE(fails_with({"synth", "--preset", "tiny", "-o", dir.string()}, {dir.string(), "not an empty directory"}));
  EXPECT_EQ(read_text_file(dir / "keep.txt"), "precious");
  EXPECT_EQ(std::distance(fs::directory_iterator(dir), fs::directory_iterator{}), 1);
  // Over an existing export too.
  EXPECT_TRUE(fails_with({"synth", "--preset", "tiny", "-o", model().string()}, {model().string()}));
}

TEST_F(Cli, SynthBadOptions) {
  EXPECT_TRUE(fails_with({"synth", "--preset", "huge", "-o", (tmp / "x").string()}, {"huge"}));
  EXPECT_TRUE(fails_with({"synth", "--dtype", "f16", "-o", (tmp / "y").string()}, {"--dtype", "f16"}));
  EXPECT_TRUE(fails_with({"synth", "--task", "mujoco", "-o", (tmp / "z").string()}, {"'mujoco'", "robotwin or libero"}));
  EXPECT_FALSE(fs::exists(tmp / "z"));
}

// `wam synth --task libero`: FastWAM's LIBERO layout (7-D actions, 8-D state, a 14 x 28 latent), which the
// whole chain takes: inspect validates it, the reference executor and the engine run it, in its shapes.
TEST_F(Cli, SynthLiberoTaskInspectsConvertsAndRuns) {
  const Result help = wam({"synth", "--help"});
  EXPECT_EQ(help.code, 0) << help;
  for (const char* part : {"--task", "robotwin", "libero"}) EXPECT_NE(help.out.find(part), std::string::npos) << part << "\n" << help;

  const fs::path dir = tmp / "libero";
  const Result r = wam({"synth", "--preset", "tiny", "--task", "libero", "-o", dir.string()});
  ASSERT_EQ(r.code, 0) << r;
  const json config = json::parse(read_text_file(dir / "config.json"));
  EXPECT_EQ(config["action"]["action_dim"], 7);
  EXPECT_EQ(config["context"]["proprio_dim"], 8);
  EXPECT_EQ(config["observation"]["latent_h"], 14);
  EXPECT_EQ(config["observation"]["latent_w"], 28);
  EXPECT_EQ(config["synth"]["task"], "libero");
  EXPECT_EQ(json::parse(read_text_file(dir / "stats.json"))["gate"]["arms"], json::parse("[[0, 1, 2, 3, 4, 5]]"));
  const Result inspect = wam({"inspect", dir.string(), "--json"});
  ASSERT_EQ(inspect.code, 0) << inspect;
  EXPECT_EQ(json::parse(inspect.out)["lora"]["applied"], 23);

  const fs::path bundle = tmp / "libero.wamb";
  const Result convert = wam({"convert", dir.string(), "-o", bundle.string()});
  ASSERT_EQ(convert.code, 0) << convert;
  const fs::path reference = tmp / "reference.safetensors", engine = tmp / "engine.safetensors";
  const Result ref = wam({"run", dir.string(), "--policy", "fixed:4", "--seed", "2", "-o", reference.string()});
  ASSERT_EQ(ref.code, 0) << ref;
  const Result eng = wam({"run", bundle.string(), "--policy", "fixed:4", "--inputs", reference.string(), "-o", engine.string()});
  ASSERT_EQ(eng.code, 0) << eng;
  const SafetensorsFile a = SafetensorsFile::open(reference), b = SafetensorsFile::open(engine);
  EXPECT_EQ(a.entry("noise").shape, (Shape{8, 7}));
  EXPECT_EQ(a.entry("state").shape, (Shape{8}));
  EXPECT_EQ(a.entry("obs_latent").shape, (Shape{8, 1, 14, 28}));
  for (const char* name : {"action", "action_normalized", "preview"}) {
    EXPECT_EQ(a.entry(name).shape, (Shape{8, 7})) << name;
    EXPECT_EQ(b.entry(name).shape, (Shape{8, 7})) << name;
    EXPECT_TRUE(testing::all_close(b.tensor(name), a.tensor(name), testing::kAtol, testing::kRtol)) << name;
  }
  const fs::path gate = tmp / "gate.safetensors";
  const Result g = wam({"run", bundle.string(), "--policy", "gate", "-o", gate.string(), "--json"});
  ASSERT_EQ(g.code, 0) << g;
}

// A motus export: synthesized, inspected (per-expert parameters, what upstream's aliases and VLM weights would add is
// reported, not silently dropped), and refused by convert and run, which say what is not built yet.
TEST_F(Cli, MotusExportsAreInspectedButNotYetRun) {
  const fs::path dir = tmp / "motus";
  const Result r = wam({"synth", "--family", "motus", "--preset", "tiny", "-o", dir.string()});
  ASSERT_EQ(r.code, 0) << r;
  EXPECT_NE(r.out.find("wrote motus preset tiny"), std::string::npos) << r;
  // Upstream's state dict repeats the experts and holds the VLM: add one of each.
  const fs::path weights = dir / "model.safetensors";
  {
    const SafetensorsFile file = SafetensorsFile::open(weights);
    std::vector<std::pair<std::string, Tensor>> tensors;
    for (const auto& e : file.entries()) tensors.emplace_back(e.name, file.tensor(e.name));
    tensors.emplace_back("action_module.action_expert.registers", file.tensor("action_expert.registers"));
    tensors.emplace_back("vlm_model.lm_head.weight", Tensor::zeros(DType::BF16, {4, 3}));
    write_safetensors(weights.string() + ".new", tensors);
  }
  fs::rename(weights.string() + ".new", weights);
  const Result inspect = wam({"inspect", dir.string(), "--json"});
  ASSERT_EQ(inspect.code, 0) << inspect;
  const json j = json::parse(inspect.out);
  EXPECT_EQ(j["family"], "motus");
  EXPECT_EQ(j["weight_naming"], "motus");
  for (const char* part : {"video", "action", "und"}) EXPECT_GT(j["parameters"][part].get<int64_t>(), 0) << part;
  EXPECT_EQ(j["model"]["teacher_only"], true);
  ASSERT_EQ(j["ignored"].size(), 2u);
  EXPECT_EQ(j["ignored"][0]["tensors"], 1);
  EXPECT_EQ(j["ignored"][0]["example"], "action_module.action_expert.registers");
  EXPECT_EQ(j["ignored"][1]["parameters"], 12);
  const Result text = wam({"inspect", dir.string()});
  ASSERT_EQ(text.code, 0) << text;
  for (const char* part : {"motus export", "ignored: 1 tensors, 12 parameters: vlm_model.* (the VLM, Qwen3-VL",
                           "runtime: not built for motus yet (issue 22)"})
    EXPECT_NE(text.out.find(part), std::string::npos) << part << "\n" << text;
  const Result graph = wam({"inspect", dir.string(), "--graph", "step"});
  ASSERT_EQ(graph.code, 0) << graph;
  EXPECT_NE(graph.out.find("video_model.wan_model.blocks.1.self_attn:attention"), std::string::npos);
  for (const std::vector<std::string>& args : {std::vector<std::string>{"convert", dir.string(), "-o", (tmp / "m.wamb").string()},
                                               std::vector<std::string>{"run", dir.string(), "-o", (tmp / "out.safetensors").string()}}) {
    const Result refused = wam(args);
    EXPECT_EQ(refused.code, 1) << refused;
    EXPECT_NE(refused.err.find("family motus: its import, wam inspect and graphs are built, but compiling it into a bundle and "
                               "running it (the two-modality runtime) are not yet (issue 22)"),
              std::string::npos)
        << refused;
  }
}

TEST_F(Cli, RunRejectsBadPolicies) {
  const std::string out = (tmp / "out.safetensors").string();
  EXPECT_TRUE(fails_with({"run", model().string(), "--policy", "fixed:11", "-o", out}, {"fixed:11", "budget 11", "not one this model can run"}));
  EXPECT_TRUE(fails_with({"run", model().string(), "--policy", "bogus", "-o", out}, {"--policy", "'bogus'", "fixed:K"}));
  EXPECT_TRUE(fails_with({"run", model().string(), "--policy", "fixed:", "-o", out}, {"--policy", "'fixed:'"}));
  EXPECT_FALSE(fs::exists(out));
}

TEST_F(Cli, RunRejectsMisshapenInputs) {
  const fs::path inputs = tmp / "in.safetensors";
  write_safetensors(inputs, {{"noise", Tensor::from_f32({3, 3}, std::vector<float>(9, 0.0f))}});
  const std::string out = (tmp / "out.safetensors").string();
  EXPECT_TRUE(fails_with({"run", model().string(), "--inputs", inputs.string(), "-o", out}, {inputs.string(), "'noise'", "[8, 14]", "[3, 3]"}));
  write_safetensors(inputs, {{"nosie", Tensor::from_f32({8, 14}, std::vector<float>(8 * 14, 0.0f))}});
  EXPECT_TRUE(fails_with({"run", model().string(), "--inputs", inputs.string(), "-o", out}, {inputs.string(), "'nosie'", "not an input"}));
  const std::string missing = (tmp / "missing.safetensors").string();
  EXPECT_TRUE(fails_with({"run", model().string(), "--inputs", missing, "-o", out}, {missing}));
  EXPECT_FALSE(fs::exists(out));
}

TEST_F(Cli, UsageErrorsExitNonZero) {
  const Result none = wam({});
  EXPECT_NE(none.code, 0) << none;
  const Result unknown = wam({"frobnicate"});
  EXPECT_NE(unknown.code, 0) << unknown;
  const Result help = wam({"--help"});
  EXPECT_EQ(help.code, 0) << help;
  EXPECT_NE(help.out.find("synth"), std::string::npos);
}

TEST_F(Cli, AnUnknownIsaIsNamedByEveryCommandThatTakesOne) {  // tools/isa_flag.h
  const std::string b = bundle().string(), out = (tmp / "out.safetensors").string();
  const std::vector<std::vector<std::string>> commands = {{"run", b, "-o", out}, {"bench", b, "--calls", "1"},
                                                          {"inspect", b}, {"encode", b, "--images", "x.png", "-o", out},
                                                          {"label", b, "--data", tmp.path().string(), "-o", out}};
  for (std::vector<std::string> args : commands) {
    args.insert(args.end(), {"--isa", "fast"});
    EXPECT_TRUE(fails_with(args, {"--isa: unknown ISA 'fast'", "avx512bf16"})) << args[0];
  }
}

}  // namespace
}  // namespace wam

namespace wam {
namespace {

TEST_F(Cli, RunAdaptiveAndGateOnTheEngineAndTheReference) {
  for (const fs::path& m : {bundle(), model()}) {
    const fs::path out = tmp / "adaptive.safetensors";
    const Result r = wam({"run", m.string(), "--policy", "adaptive", "--seed", "3", "-o", out.string(), "--json"});
    ASSERT_EQ(r.code, 0) << r;
    const auto j = nlohmann::json::parse(r.out);
    const int budget = j["budget"];
    EXPECT_GE(budget, 1);
    EXPECT_LE(budget, 10);
    EXPECT_EQ(j["evaluations"], budget);  // exactly K* denoiser evaluations, the preview included
    EXPECT_EQ(j["step_ms"].size(), size_t(budget));
    const SafetensorsFile f = SafetensorsFile::open(out);
    EXPECT_EQ(f.entry("risk").shape, (Shape{1}));
    EXPECT_EQ(f.entry("benefit").shape, (Shape{10, 1}));
    const float rho = f.tensor("risk").data_as<float>()[0];
    EXPECT_GT(rho, 0.0f);
    EXPECT_LT(rho, 1.0f);

    const fs::path gate = tmp / "gate.safetensors";
    const Result g = wam({"run", m.string(), "--policy", "gate", "-o", gate.string(), "--json"});
    ASSERT_EQ(g.code, 0) << g;
    const auto gj = nlohmann::json::parse(g.out);
    const int n = gj["budget"];
    EXPECT_EQ(gj["evaluations"], n == 1 ? 1 : 1 + n);  // the probe, then a complete N-step rerun
    EXPECT_EQ(SafetensorsFile::open(gate).entry("frames").shape, (Shape{3, 48, 64, 3}));  // generated, kept
  }
}

TEST_F(Cli, RunTraceWritesAChromeTraceOfTheCall) {
  const fs::path trace = tmp / "trace.json";
  const Result r = wam({"run", bundle().string(), "--policy", "fixed:2", "-o", (tmp / "o.safetensors").string(), "--trace", trace.string(), "--json"});
  ASSERT_EQ(r.code, 0) << r;
  EXPECT_EQ(nlohmann::json::parse(r.out)["profile"]["steps"]["preview"]["count"], 1);
  std::ifstream in(trace);
  const auto t = nlohmann::json::parse(in);
  int calls = 0, steps = 0;
  for (const auto& e : t["traceEvents"]) calls += e.value("cat", "") == "call", steps += e.value("cat", "") == "step";
  EXPECT_EQ(calls, 1);
  EXPECT_EQ(steps, 4);  // the instruction's stage (a new session's first call), the prologue and two evaluations
  EXPECT_EQ(nlohmann::json::parse(r.out)["profile"]["steps"]["instruction"]["count"], 1);
  EXPECT_TRUE(fails_with({"run", model().string(), "-o", (tmp / "p.safetensors").string(), "--trace", trace.string()}, {"--trace", "export directory"}));
}

TEST_F(Cli, RunRejectsNonFiniteInputsUnlessAllowed) {
  const fs::path inputs = tmp / "in.safetensors";
  std::vector<float> noise(8 * 14, 0.5f);
  noise[17] = std::nanf("");
  write_safetensors(inputs, {{"noise", Tensor::from_f32({8, 14}, noise)}});
  const std::string out = (tmp / "out.safetensors").string();
  EXPECT_TRUE(fails_with({"run", bundle().string(), "--inputs", inputs.string(), "--policy", "fixed:2", "-o", out}, {"noise", "non-finite", "index 17"}));
  EXPECT_FALSE(fs::exists(out));
  const Result r = wam({"run", bundle().string(), "--inputs", inputs.string(), "--policy", "fixed:2", "-o", out, "--allow-nonfinite"});
  EXPECT_EQ(r.code, 0) << r;
}

TEST_F(Cli, RunDeadlineLowersTheBudgetAndSaysSo) {
  const std::string out = (tmp / "out.safetensors").string();
  const Result r = wam({"run", bundle().string(), "--policy", "fixed:10", "--deadline-ms", "0.000001", "-o", out, "--json"});
  ASSERT_EQ(r.code, 0) << r;
  const auto j = nlohmann::json::parse(r.out);
  EXPECT_EQ(j["requested_budget"], 10);
  EXPECT_EQ(j["budget"], 1);  // nothing fits: the cheapest budget
  EXPECT_EQ(j["deadline_lowered"], true);
  EXPECT_TRUE(fails_with({"run", bundle().string(), "--deadline-ms", "-3", "-o", out}, {"deadline_ms", "-3"}));
}

TEST_F(Cli, BenchTimesBudgetsAndPoliciesIntoJsonAndAPlot) {
  const fs::path json = tmp / "bench.json", plot = tmp / "bench.png", trace = tmp / "trace.json";
  const Result r = wam({"bench", bundle().string(), "--budgets", "1-2,4", "--calls", "3", "--warmup", "1", "--threads", "1",
                        "--json", json.string(), "--plot", plot.string(), "--trace", trace.string()});
  ASSERT_EQ(r.code, 0) << r;
  std::ifstream in(json);
  const auto j = nlohmann::json::parse(in);
  EXPECT_EQ(j["threads"], 1);
  ASSERT_EQ(j["budgets"].size(), 3u);
  EXPECT_EQ(j["budgets"][2]["budget"], 4);
  EXPECT_EQ(j["budgets"][2]["evaluations"], 4.0);
  for (const char* key : {"prologue_ms", "step_ms", "call_ms"})
    for (const char* p : {"p50", "p90", "p99", "max"}) EXPECT_TRUE(j["budgets"][0][key].contains(p)) << key << " " << p;
  ASSERT_EQ(j["policies"].size(), 2u);
  EXPECT_EQ(j["policies"][0]["policy"], "adaptive");
  EXPECT_EQ(j["policies"][1]["policy"], "gate");
  for (const auto& p : j["policies"]) {
    int calls = 0;
    for (const auto& [k, n] : p["budget_histogram"].items()) calls += n.get<int>();
    EXPECT_EQ(calls, 3) << p.dump();
    EXPECT_GE(p["mean_budget"].get<double>(), 1.0);
    EXPECT_TRUE(p["scheduler_ms"].contains("p99"));
  }
  EXPECT_GT(fs::file_size(plot), 1000u);
  {  // a PNG of 1200 x 800 (tools/bench_plot.h): the signature, then IHDR's big-endian width and height
    const std::string png = read_text_file(plot);
    ASSERT_GT(png.size(), 24u);
    EXPECT_EQ(png.substr(0, 8), "\x89PNG\r\n\x1a\n");
    auto be32 = [&](size_t at) { return (uint32_t(uint8_t(png[at])) << 24) | (uint32_t(uint8_t(png[at + 1])) << 16) | (uint32_t(uint8_t(png[at + 2])) << 8) | uint8_t(png[at + 3]); };
    EXPECT_EQ(be32(16), 1200u);
    EXPECT_EQ(be32(20), 800u);
  }
  // Interleaved: every round runs each of the 5 rows once, so each row's 3 timed calls are one per round, and
  // together the rows' positions are the whole run 0..14.
  EXPECT_EQ(j["interleaved"], true);
  std::vector<int> positions;
  for (const char* kind : {"budgets", "policies"})
    for (const auto& row : j[kind]) {
      ASSERT_EQ(row["sequence"].size(), 3u) << row.dump();
      for (int round = 0; round < 3; ++round) {
        const int at = row["sequence"][size_t(round)].get<int>();
        EXPECT_EQ(at / 5, round) << row.dump();
        positions.push_back(at);
      }
    }
  std::sort(positions.begin(), positions.end());
  for (int i = 0; i < 15; ++i) EXPECT_EQ(positions[size_t(i)], i);
  EXPECT_NE(r.out.find("rows interleaved call by call"), std::string::npos) << r;
  // Without --images nothing is encoded: no canvas or encoder parts.
  EXPECT_TRUE(j["images"].is_null());
  EXPECT_FALSE(j["budgets"][0].contains("encoder_ms"));
  EXPECT_EQ(r.out.find("encoder p50"), std::string::npos) << r;
  // The profile of the timed calls: one call event per timed call of every row, ops with FLOPs.
  EXPECT_EQ(j["profile"]["calls"]["fixed"]["count"], 9);
  EXPECT_EQ(j["profile"]["calls"]["adaptive"]["count"], 3);
  EXPECT_GT(j["profile"]["ops"]["Linear"]["flops"].get<double>(), 0.0) << j["profile"]["ops"].dump();
  std::ifstream trace_in(trace);
  const auto t = nlohmann::json::parse(trace_in);
  EXPECT_GT(t["traceEvents"].size(), 100u);
  EXPECT_TRUE(fails_with({"bench", bundle().string(), "--policy", "adaptive,bogus"}, {"--policy", "bogus"}));
  EXPECT_TRUE(fails_with({"bench", bundle().string(), "--budgets", "3-1"}, {"--budgets", "3-1"}));
  EXPECT_TRUE(fails_with({"bench", bundle().string(), "--calls", "1", "--plot", (tmp / "x.notanimage").string()}, {"x.notanimage"}));
  const std::string nowhere = (tmp / "no-such-dir" / "plot.png").string();
  EXPECT_TRUE(fails_with({"bench", bundle().string(), "--calls", "1", "--plot", nowhere}, {nowhere, "directory does not exist"}));
}

// --images: every call, warm-up and timed, builds the canvas of the camera images and encodes it (a bundle
// converted with --vae: the tiny export and a width-8 VAE); each row reports both parts (p50 / p90 / p99 / max, as
// the prologue) in the table and the JSON, and the profile has one canvas and one encoder step per timed call.
TEST_F(Cli, BenchEncodesTheCameraImagesInEveryCall) {
  const fs::path vae = tmp / "vae.safetensors", encoded = tmp / "encoded.wamb";
  write_safetensors(vae, testing::wan_vae_checkpoint(8, 8, 11), {});  // z = the tiny preset's video.in_dim
  Result r = wam({"convert", model().string(), "--vae", vae.string(), "-o", encoded.string()});
  ASSERT_EQ(r.code, 0) << r;
  std::vector<std::string> images;
  for (int i = 0; i < 3; ++i) {  // the tiny robotwin canvas's three cameras, each frame of its own size
    RgbImage image(30 + 10 * i, 40 + 7 * i);
    for (size_t p = 0; p < image.pixels.size(); ++p) image.pixels[p] = uint8_t((p * 37 + size_t(i) * 11) % 251);
    images.push_back((tmp / cat("camera", i, ".png")).string());
    write_rgb_png(images.back(), image.view());
  }
  const std::string list = images[0] + "," + images[1] + "," + images[2];
  const fs::path json_file = tmp / "bench.json", plot = tmp / "bench.png", trace = tmp / "trace.json";
  r = wam({"bench", encoded.string(), "--images", list, "--budgets", "1,2", "--policy", "adaptive", "--calls", "3", "--warmup", "1",
           "--threads", "1", "--json", json_file.string(), "--plot", plot.string(), "--trace", trace.string()});
  ASSERT_EQ(r.code, 0) << r;
  EXPECT_NE(r.out.find("every call encodes 3 camera images (canvas 64 x 96"), std::string::npos) << r;
  EXPECT_NE(r.out.find("canvas p50"), std::string::npos) << r;
  EXPECT_NE(r.out.find("encoder p50"), std::string::npos) << r;
  std::ifstream in(json_file);
  const auto j = nlohmann::json::parse(in);
  ASSERT_EQ(j["images"]["files"].size(), 3u) << j["images"].dump();
  EXPECT_EQ(j["images"]["files"][2], images[2]);
  EXPECT_EQ(j["images"]["canvas"], json::array({64, 96}));
  EXPECT_GT(j["images"]["encoder_flops"].get<double>(), 0.0);
  ASSERT_EQ(j["budgets"].size(), 2u);
  ASSERT_EQ(j["policies"].size(), 1u);
  for (const char* kind : {"budgets", "policies"})
    for (const auto& row : j[kind]) {
      for (const char* key : {"canvas_ms", "encoder_ms"})
        for (const char* p : {"p50", "p90", "p99", "max"}) EXPECT_TRUE(row[key].contains(p)) << key << " " << p << " " << row.dump();
      EXPECT_GT(row["canvas_ms"]["p50"].get<double>(), 0.0) << row.dump();
      EXPECT_GT(row["encoder_ms"]["p50"].get<double>(), 0.0) << row.dump();
      EXPECT_GT(row["encoder_gflops"].get<double>(), 0.0) << row.dump();
      // Each call's call_ms holds its canvas and encoder: call > encoder call by call, so at every rank.
      EXPECT_GT(row["call_ms"]["p50"].get<double>(), row["encoder_ms"]["p50"].get<double>()) << row.dump();
      EXPECT_GT(row["call_ms"]["max"].get<double>(), row["encoder_ms"]["max"].get<double>()) << row.dump();
    }
  EXPECT_EQ(j["profile"]["steps"]["canvas"]["count"], 9) << j["profile"]["steps"].dump();  // 3 rows x 3 timed calls
  EXPECT_EQ(j["profile"]["steps"]["encoder"]["count"], 9) << j["profile"]["steps"].dump();
  EXPECT_GT(j["profile"]["ops"]["Conv2d"]["flops"].get<double>(), 0.0) << j["profile"]["ops"].dump();
  EXPECT_GT(fs::file_size(plot), 1000u);

  // A bundle without an encoder names --vae; a wrong number of images, or one that is not there, is refused
  // before any call, naming the flag or the file.
  EXPECT_TRUE(fails_with({"bench", bundle().string(), "--images", list, "--calls", "1"}, {"has no image encoder", "--vae"}));
  EXPECT_TRUE(fails_with({"bench", encoded.string(), "--images", images[0] + "," + images[1], "--calls", "1"},
                         {"--images: 2 images, expected 3", "head, left, right"}));
  const std::string absent = (tmp / "absent.png").string();
  EXPECT_TRUE(fails_with({"bench", encoded.string(), "--images", images[0] + "," + images[1] + "," + absent, "--calls", "1"},
                         {absent}));
}

// --pause idles before every timed call and says so in the table and the JSON; a bad value is an error.
TEST_F(Cli, BenchPausesBeforeEachTimedCall) {
  const fs::path json = tmp / "pause.json";
  const std::string model = bundle().string();  // converted before the clock starts
  const auto start = std::chrono::steady_clock::now();
  const Result r = wam({"bench", model, "--budgets", "1", "--policy", "fixed:1", "--calls", "3", "--warmup", "1",
                        "--threads", "1", "--pause", "0.25", "--json", json.string()});
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
  ASSERT_EQ(r.code, 0) << r;
  EXPECT_GE(seconds, 3 * 0.25);
  EXPECT_NE(r.out.find("each after a pause of 0.25 s"), std::string::npos) << r;
  std::ifstream in(json);
  EXPECT_EQ(nlohmann::json::parse(in)["pause_s"], 0.25);
  for (const char* bad : {"-1", "nan", "4000"})
    EXPECT_TRUE(fails_with({"bench", model, "--calls", "1", "--pause", bad}, {"--pause", bad})) << bad;
}

// A bundle of the older layout, its packed weights off the cache lines (here: a 4-byte tensor ahead of them),
// still runs, and inspect and bench say that converting it again makes its GEMMs faster.
TEST_F(Cli, InspectAndBenchSayWhenPackedWeightsAreMisaligned) {
  const Result aligned = wam({"inspect", bundle().string(), "--json"});
  ASSERT_EQ(aligned.code, 0) << aligned;
  const auto j = nlohmann::json::parse(aligned.out);
  EXPECT_GT(j["packed_weights"]["count"].get<int>(), 0);
  EXPECT_EQ(j["packed_weights"]["misaligned"], 0);
  const Result aligned_text = wam({"inspect", bundle().string()});
  EXPECT_EQ(aligned_text.out.find("not 64-byte aligned"), std::string::npos) << aligned_text;

  const fs::path shifted = tmp / "shifted.wamb";
  testing::write_misaligned_copy(bundle(), shifted);
  const Result text = wam({"inspect", shifted.string()});
  ASSERT_EQ(text.code, 0) << text;
  const std::string count = j["packed_weights"]["count"].dump();
  EXPECT_NE(text.out.find("packed weights: " + count + " of " + count + " not 64-byte aligned"), std::string::npos) << text;
  const Result bench = wam({"bench", shifted.string(), "--budgets", "1", "--policy", "fixed:1", "--calls", "1", "--warmup", "0"});
  ASSERT_EQ(bench.code, 0) << bench;
  EXPECT_NE(bench.err.find("are not 64-byte aligned (written by an older wam): its GEMMs run slower; convert it again"),
            std::string::npos) << bench;
}

// --inputs may be repeated (the instruction's text from one file, the observation from another), as a user of
// the released checkpoints has them; the run equals one with a single file, and overlapping files are refused.
TEST_F(Cli, RunTakesItsInputsFromSeveralFiles) {
  const fs::path first = tmp / "first.safetensors";
  ASSERT_EQ(wam({"run", bundle().string(), "--policy", "fixed:2", "-o", first.string(), "--seed", "5"}).code, 0);
  const SafetensorsFile all = SafetensorsFile::open(first);
  const fs::path text = tmp / "text.safetensors", rest = tmp / "rest.safetensors";
  write_safetensors(text, {{"text", all.tensor("text")}});
  write_safetensors(rest, {{"noise", all.tensor("noise")}, {"state", all.tensor("state")}, {"obs_latent", all.tensor("obs_latent")}});
  const fs::path second = tmp / "second.safetensors";
  const Result r = wam({"run", bundle().string(), "--policy", "fixed:2", "--inputs", text.string(), "--inputs", rest.string(),
                        "-o", second.string(), "--json"});
  ASSERT_EQ(r.code, 0) << r;
  EXPECT_FALSE(json::parse(r.out).contains("generated_inputs")) << r.out;
  EXPECT_EQ(SafetensorsFile::open(second).tensor("action").to_f32(), all.tensor("action").to_f32());
  EXPECT_TRUE(fails_with({"run", bundle().string(), "--inputs", text.string(), "--inputs", first.string(), "-o", second.string()},
                         {first.string(), "'text'", "also in " + text.string()}));
}

// --mlock locks the bundle in memory; a lock the system refuses (RLIMIT_MEMLOCK of 64 KiB, and for root
// without CAP_IPC_LOCK, which would ignore the limit) is one clear error naming the limit, not a crash.
TEST_F(Cli, MlockLocksTheWeightsOrSaysWhyNot) {
  const std::string out = (tmp / "out.safetensors").string();
  Result r = wam({"run", bundle().string(), "--mlock", "-o", out});
  ASSERT_EQ(r.code, 0) << r;
  r = wam({"bench", bundle().string(), "--mlock", "--budgets", "1", "--policy", "adaptive", "--calls", "1", "--warmup", "0"});
  ASSERT_EQ(r.code, 0) << r;
  EXPECT_NE(r.out.find("weights locked in memory (--mlock)"), std::string::npos) << r;

  EXPECT_TRUE(fails_with({"run", model().string(), "--mlock", "-o", out}, {"--mlock", "export directory"}));

  // The sanitizers' runtimes replace mlock with a no-op that returns 0 (compiler-rt's sanitizer_common), so an
  // instrumented wam cannot be refused a lock; the plain build, which CI runs first, checks the refusal.
#if defined(__SANITIZE_ADDRESS__) || defined(__SANITIZE_THREAD__)
  GTEST_SKIP() << "the sanitizer runtime's mlock never fails; the refusal is checked in the plain build";
#elif defined(__has_feature)
#if __has_feature(address_sanitizer) || __has_feature(thread_sanitizer)
  GTEST_SKIP() << "the sanitizer runtime's mlock never fails; the refusal is checked in the plain build";
#endif
#endif
  const std::string limited = std::string(::geteuid() == 0 ? "setpriv --bounding-set=-ipc_lock " : "") + "sh -c " +
                              testing::shell_quote("ulimit -l 64 && exec " + testing::shell_quote(WAM_CLI) + " run " +
                                                   testing::shell_quote(bundle().string()) + " --mlock -o " +
                                                   testing::shell_quote(out + ".2"));
  const fs::path err = tmp / "mlock-stderr.txt";
  const int status = std::system((limited + " 2>" + testing::shell_quote(err.string()) + " >/dev/null </dev/null").c_str());
  ASSERT_TRUE(WIFEXITED(status)) << limited;
  EXPECT_EQ(WEXITSTATUS(status), 1) << read_text_file(err);
  const std::string message = read_text_file(err);
  EXPECT_EQ(message.rfind("wam: error: " + bundle().string() + ": cannot lock its ", 0), 0u) << message;
  EXPECT_NE(message.find("this process may lock 65536 bytes (RLIMIT_MEMLOCK)"), std::string::npos) << message;
  EXPECT_FALSE(fs::exists(out + ".2"));
}

// A teacher-only model (the released checkpoints' kind) through every command a user runs on one.
TEST_F(Cli, TeacherOnlySynthInspectConvertRunAndBench) {
  const fs::path dir = tmp / "teacher", bundle = tmp / "teacher.wamb";
  ASSERT_EQ(wam({"synth", "--preset", "tiny", "--teacher-only", "-o", dir.string()}).code, 0);
  Result r = wam({"inspect", dir.string(), "--json"});
  ASSERT_EQ(r.code, 0) << r;
  json j = json::parse(r.out);
  EXPECT_EQ(j["model"]["teacher_only"], true);
  EXPECT_EQ(j["model"]["default_policy"], "fixed:10");
  EXPECT_FALSE(j["graphs"].contains("scheduler"));
  r = wam({"inspect", dir.string()});
  EXPECT_NE(r.out.find("model: teacher-only (the base model alone"), std::string::npos) << r;
  EXPECT_NE(r.out.find("lora: none (no adapter/)"), std::string::npos) << r;
  EXPECT_TRUE(fails_with({"inspect", dir.string(), "--graph", "scheduler"}, {"has no scheduler", "teacher-only"}));

  r = wam({"convert", dir.string(), "-o", bundle.string()});
  ASSERT_EQ(r.code, 0) << r;
  EXPECT_NE(r.err.find("a teacher-only model"), std::string::npos) << r;
  r = wam({"inspect", bundle.string(), "--json"});
  ASSERT_EQ(r.code, 0) << r;
  j = json::parse(r.out);
  EXPECT_EQ(j["model"]["teacher_only"], true);
  EXPECT_FALSE(j["plans"].contains("scheduler"));

  const fs::path out = tmp / "out.safetensors";
  r = wam({"run", bundle.string(), "-o", out.string(), "--json"});
  ASSERT_EQ(r.code, 0) << r;
  EXPECT_EQ(json::parse(r.out)["policy"], "fixed:10");
  EXPECT_EQ(json::parse(r.out)["evaluations"], 10);
  const SafetensorsFile file = SafetensorsFile::open(out);
  EXPECT_EQ(file.metadata().at("policy"), "fixed:10");
  EXPECT_FALSE(file.contains("risk"));
  EXPECT_FALSE(file.contains("benefit"));
  // The reference executor on the export agrees, by default too.
  const fs::path ref = tmp / "ref.safetensors";
  ASSERT_EQ(wam({"run", dir.string(), "--inputs", out.string(), "-o", ref.string()}).code, 0);
  EXPECT_TRUE(testing::all_close(SafetensorsFile::open(ref).tensor("action"), file.tensor("action"), testing::kAtol, testing::kRtol));

  EXPECT_TRUE(fails_with({"run", bundle.string(), "--policy", "adaptive", "-o", out.string()},
                         {"adaptive policy: this model has no scheduler", "teacher-only", "fixed:10"}));
  EXPECT_TRUE(fails_with({"bench", bundle.string(), "--policy", "adaptive"}, {"--policy", "adaptive needs a scheduler"}));
  r = wam({"bench", bundle.string(), "--budgets", "1,10", "--calls", "1", "--warmup", "0"});
  ASSERT_EQ(r.code, 0) << r;
  EXPECT_NE(r.err.find("adaptive: not timed"), std::string::npos) << r;
  EXPECT_EQ(r.out.find("adaptive"), std::string::npos) << r;
}

}  // namespace
}  // namespace wam
