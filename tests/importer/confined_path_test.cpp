// Files of an export stay inside its directory (importer/confined_path.h): absolute names, "..", symbolic
// links that leave the directory and files that are not regular files (a FIFO would block the reader) are
// rejected with the path named; links that stay inside are followed. The shard names of an HF index are
// covered in safetensors_test.cpp (WeightStoreTest.RejectsShardNamesThatAreNotPlainFileNames and
// RejectsSymlinkResolvingOutsideTheDirectory).
#include <gtest/gtest.h>
#include <sys/stat.h>

#include <string>

#include "importer/confined_path.h"
#include "importer/export.h"
#include "importer/safetensors.h"
#include "importer/synth.h"
#include "tests/test_util.h"

namespace wam {
namespace {

namespace fs = std::filesystem;
using testing::throws_with;

class ConfinedPathTest : public ::testing::Test {
 protected:
  // A tiny export at tmp/<name>.
  fs::path export_dir(const std::string& name) {
    const fs::path dir = tmp / name;
    synthesize_export(dir, SynthOptions{});
    return dir;
  }
  testing::TempDir tmp;
};

TEST_F(ConfinedPathTest, RejectsAbsoluteDotDotEmptyAndNulNames) {
  const fs::path dir = tmp.path();
  EXPECT_TRUE(throws_with([&] { confined_path(dir, "/etc/passwd"); }, {"/etc/passwd", "an absolute path"}));
  EXPECT_TRUE(throws_with([&] { confined_path(dir, "../outside.json"); }, {"'..' leads out of the export directory"}));
  // Even a ".." that would come back inside: the name itself must not climb.
  EXPECT_TRUE(throws_with([&] { confined_path(dir, "adapter/../../x"); }, {"'..'"}));
  EXPECT_TRUE(throws_with([&] { confined_path(dir, "adapter/../config.json"); }, {"'..'"}));
  EXPECT_TRUE(throws_with([&] { confined_path(dir, ""); }, {"an empty file name"}));
  EXPECT_TRUE(throws_with([&] { confined_path(dir, std::string("a\0b", 3)); }, {"NUL"}));
}

TEST_F(ConfinedPathTest, MissingAndDanglingPathsAreLeftToTheCaller) {
  const fs::path dir = tmp.path();
  EXPECT_EQ(confined_path(dir, "config.json"), dir / "config.json");
  fs::create_symlink(tmp / "nowhere", dir / "stats.json");
  EXPECT_EQ(confined_path(dir, "stats.json"), dir / "stats.json");
}

TEST_F(ConfinedPathTest, ImportRejectsAFileLinkedFromOutside) {
  const fs::path outside = export_dir("outside");
  for (const char* name : {"config.json", "model.safetensors", "stats.json", "scheduler.safetensors", "adapter/adapter_model.safetensors"}) {
    const fs::path dir = export_dir(cat("linked-", fs::path(name).filename().string()));
    fs::remove(dir / name);
    fs::create_symlink(outside / name, dir / name);
    EXPECT_TRUE(throws_with([&] { load_export(dir); },
                            {(dir / name).string(), ": resolves to " + fs::canonical(outside / name).string(), "outside the export directory"}))
        << name;
  }
}

TEST_F(ConfinedPathTest, ImportRejectsAnAdapterDirectoryLinkedFromOutside) {
  const fs::path outside = export_dir("outside");
  const fs::path dir = export_dir("linked-adapter");
  fs::remove_all(dir / "adapter");
  fs::create_directory_symlink(outside / "adapter", dir / "adapter");
  EXPECT_TRUE(throws_with([&] { load_export(dir); }, {(dir / "adapter" / "adapter_config.json").string(), "outside the export directory"}));
}

TEST_F(ConfinedPathTest, ImportRejectsAnIndexLinkedFromOutside) {
  const fs::path outside = tmp / "outside";
  synthesize_export(outside, SynthOptions{.shards = 2});
  const fs::path dir = tmp / "sharded";
  synthesize_export(dir, SynthOptions{.shards = 2});
  fs::remove(dir / "model.safetensors.index.json");
  fs::create_symlink(outside / "model.safetensors.index.json", dir / "model.safetensors.index.json");
  EXPECT_TRUE(throws_with([&] { load_export(dir); }, {"model.safetensors.index.json: resolves to", "outside the export directory"}));
}

TEST_F(ConfinedPathTest, ImportFollowsLinksThatStayInside) {
  // The layout of a Hugging Face snapshot: the names link to blobs kept inside the same directory.
  const fs::path dir = export_dir("inside");
  fs::create_directory(dir / "blobs");
  for (const char* name : {"model.safetensors", "config.json"}) {
    fs::rename(dir / name, dir / "blobs" / name);
    fs::create_symlink(fs::path("blobs") / name, dir / name);
  }
  const Export ex = load_export(dir);
  EXPECT_GT(ex.weights.size(), 0u);
}

TEST_F(ConfinedPathTest, FifosAreRejectedWithoutBlocking) {
  const fs::path dir = export_dir("fifo");
  fs::remove(dir / "adapter" / "adapter_config.json");
  ASSERT_EQ(::mkfifo((dir / "adapter" / "adapter_config.json").c_str(), 0600), 0);
  EXPECT_TRUE(throws_with([&] { load_export(dir); }, {(dir / "adapter" / "adapter_config.json").string(), "not a regular file"}));
  // The safetensors reader on its own (`wam inspect FILE`, `wam run --inputs FILE`) opens without waiting
  // for a writer, then refuses.
  const fs::path fifo = tmp / "inputs.safetensors";
  ASSERT_EQ(::mkfifo(fifo.c_str(), 0600), 0);
  EXPECT_TRUE(throws_with([&] { SafetensorsFile::open(fifo); }, {fifo.string(), "not a regular file"}));
}

}  // namespace
}  // namespace wam
