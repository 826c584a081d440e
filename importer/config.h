// config.json of an export: parsed into a ModelConfig, every field checked. Errors name the file and the
// field path and say what was expected: "config.json: action.num_heads: expected a positive integer, got -3".
#pragma once

#include <filesystem>
#include <string>

#include "graph/model_config.h"

namespace wam {

ModelConfig parse_config(const std::string& json_text, const std::string& file_label = "config.json");
ModelConfig read_config(const std::filesystem::path& path);
// The JSON text that parse_config() reads back into the same ModelConfig (wam synth writes it).
std::string config_to_json(const ModelConfig& config);

}  // namespace wam
