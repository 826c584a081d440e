add_library(wam_graph STATIC ir.cpp derived_weights.cpp dump.cpp rewrite.cpp pipeline.cpp schedule.cpp serialize.cpp builders/blocks.cpp builders/fastwam.cpp builders/motus.cpp builders/wan_vae.cpp
  passes/constant_folding.cpp passes/dead_code.cpp passes/lora_fusion.cpp passes/hoisting.cpp passes/instruction_split.cpp passes/fusion.cpp passes/weight_layout.cpp
  passes/memory_plan.cpp)
target_link_libraries(wam_graph PUBLIC wam_base nlohmann_json::nlohmann_json)
