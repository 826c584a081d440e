// Files of an export are confined to its directory. Every file the importer opens, whether by a fixed name
// (config.json, adapter/adapter_model.safetensors, ...) or by a name another file gives (the shard names of
// model.safetensors.index.json), must resolve, symbolic links followed, to a regular file inside the export
// directory: a checkpoint from outside must not make the engine read, or block on, anything else.
#pragma once

#include <filesystem>

namespace wam {

// Returns `dir` / `name` once it is known to stay inside `dir`. Rejected with a wam::Error naming the path: an
// empty or absolute `name`, a ".." component, a path that resolves outside `dir` (a symbolic link anywhere on
// the way), and an existing path that is not a regular file (a FIFO would block the reader). A path that does
// not exist (or is a dangling link) is returned as is, for the caller to report as missing.
std::filesystem::path confined_path(const std::filesystem::path& dir, const std::filesystem::path& name);

// True when `inner` lies inside the directory `outer`, both already canonical.
bool path_is_within(const std::filesystem::path& inner, const std::filesystem::path& outer);

}  // namespace wam
