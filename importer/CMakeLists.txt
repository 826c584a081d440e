add_library(wam_importer STATIC prompt_template.cpp safetensors.cpp confined_path.cpp strict_json.cpp config.cpp name_map.cpp export.cpp lora.cpp synth.cpp synth_writer.cpp motus_synth.cpp wan_vae.cpp weight_check.cpp)
target_link_libraries(wam_importer PUBLIC wam_graph PRIVATE nlohmann_json::nlohmann_json)
