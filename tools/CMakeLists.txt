add_executable(wam wam.cpp synth_command.cpp inspect_command.cpp run_command.cpp convert_command.cpp bench_command.cpp bench_plot.cpp budget_list.cpp canvas_command.cpp encode_command.cpp camera_files.cpp
  label_command.cpp calibrate_command.cpp isa_flag.cpp)
target_link_libraries(wam PRIVATE wam_runtime wam_text_cache wam_labels CLI11::CLI11 nlohmann_json::nlohmann_json wam_opencv_core wam_opencv_imgproc wam_opencv_imgcodecs)

# wam-soak: RSS over a long control loop on the embedding API (docs/reliability.md; scripts/soak runs it).
add_executable(wam-soak soak.cpp)
target_link_libraries(wam-soak PRIVATE wam_runtime)
