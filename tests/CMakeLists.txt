include(GoogleTest)

# One test binary per stage folder; every test is discovered into ctest.
function(wam_test name)
  cmake_parse_arguments(ARG "" "" "SOURCES;LIBS" ${ARGN})
  add_executable(${name} ${ARG_SOURCES})
  target_link_libraries(${name} PRIVATE ${ARG_LIBS} GTest::gtest GTest::gtest_main)
  target_compile_definitions(${name} PRIVATE
    WAM_TEST_DATA_DIR="${CMAKE_SOURCE_DIR}/tests/data"
    WAM_GOLDEN_DIR="${CMAKE_SOURCE_DIR}/tests/reference/goldens")
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60)
endfunction()

wam_test(base_test SOURCES base/atomic_file_test.cpp base/text_file_test.cpp LIBS wam_base)

wam_test(importer_test
  SOURCES importer/safetensors_test.cpp importer/lora_test.cpp importer/config_test.cpp importer/name_map_test.cpp importer/export_test.cpp
  LIBS wam_importer)

wam_test(engine_test
  SOURCES engine/reference_executor_golden_test.cpp engine/reference_executor_test.cpp
  LIBS wam_runtime nlohmann_json::nlohmann_json)

# Kernel tests: every file in tests/kernels/ (one per kernel family), each run on every ISA.
file(GLOB kernel_test_sources CONFIGURE_DEPENDS kernels/*_test.cpp)
if(kernel_test_sources)
  wam_test(kernels_test
    SOURCES ${kernel_test_sources}
    LIBS wam_kernels wam_engine)
endif()

wam_test(graph_test
  SOURCES graph/ir_test.cpp graph/derived_weights_test.cpp graph/dump_test.cpp graph/builders/fastwam_test.cpp
  LIBS wam_importer)

# The motus family (issue 22): its graphs against the PyTorch goldens, on the reference executor before and after
# compilation and as plans on every ISA.
wam_test(motus_test
  SOURCES graph/builders/motus_test.cpp
  LIBS wam_runtime nlohmann_json::nlohmann_json)

wam_test(thread_pool_test SOURCES engine/thread_pool_test.cpp LIBS wam_engine)

wam_test(graph_passes_test
  SOURCES graph/passes/lora_fusion_test.cpp graph/passes/constant_folding_test.cpp graph/passes/hoisting_test.cpp graph/passes/instruction_split_test.cpp graph/passes/fusion_test.cpp graph/passes/weight_layout_test.cpp graph/pipeline_test.cpp
  LIBS wam_runtime)

wam_test(memory_plan_test SOURCES graph/passes/memory_plan_test.cpp LIBS wam_graph)

wam_test(runtime_test
  SOURCES runtime/policy_runner_test.cpp runtime/call_io_test.cpp runtime/instruction_cache_test.cpp
  LIBS wam_runtime)

wam_test(sha256_test SOURCES runtime/sha256_test.cpp LIBS wam_sha256)

# The scheduler's offline labels, their files and the thresholds from them (runtime/labels.h, label_file.h,
# calibrate.h).
wam_test(labels_test
  SOURCES runtime/labels_test.cpp runtime/label_file_test.cpp runtime/calibrate_test.cpp
  LIBS wam_labels nlohmann_json::nlohmann_json)

# `wam label`, `wam label merge` and `wam calibrate` end to end: the real binary.
wam_test(label_cli_test
  SOURCES tools/label_test.cpp
  LIBS wam_labels nlohmann_json::nlohmann_json)
add_dependencies(label_cli_test wam)
target_compile_definitions(label_cli_test PRIVATE WAM_CLI="$<TARGET_FILE:wam>")

# The text cache (runtime/text_cache.h) and the prompt template (importer/prompt_template.h).
wam_test(text_cache_test
  SOURCES runtime/text_cache_test.cpp
  LIBS wam_text_cache)

# `wam run --instruction --text-cache` end to end: the real binary, against `--inputs` with the same text.
wam_test(instruction_cli_test
  SOURCES tools/instruction_test.cpp
  LIBS wam_text_cache wam_runtime)
add_dependencies(instruction_cli_test wam)
target_compile_definitions(instruction_cli_test PRIVATE WAM_CLI="$<TARGET_FILE:wam>")

# `wam bench --plot`'s figure (tools/bench_plot.cpp, compiled in: it is part of the wam executable).
wam_test(bench_plot_test
  SOURCES tools/bench_plot_test.cpp ${CMAKE_SOURCE_DIR}/tools/bench_plot.cpp
  LIBS wam_base wam_opencv_core wam_opencv_imgproc wam_opencv_imgcodecs)

# The `wam` binary end to end; the test runs the real executable.
wam_test(tools_test
  SOURCES tools/cli_test.cpp
  LIBS wam_runtime nlohmann_json::nlohmann_json)
add_dependencies(tools_test wam)
target_compile_definitions(tools_test PRIVATE WAM_CLI="$<TARGET_FILE:wam>")

# The committed goldens must be what PyTorch computes today: regenerate them (Debian python3-torch) from
# freshly synthesized exports and compare. Needs /usr/bin/python3 with torch; scripts/test installs it.
add_test(NAME goldens_reproducible
  COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/tests/reference/check_goldens.py $<TARGET_FILE:wam> ${CMAKE_SOURCE_DIR}/tests/reference/goldens)
set_tests_properties(goldens_reproducible PROPERTIES TIMEOUT 600)

# The Motus references (issue 22): tests/reference/upstream_motus.py, restated from upstream's modules, against
# tests/reference/motus_reference.py, written from docs/motus.md, on random tiny models and `wam synth --family motus`
# exports.
add_test(NAME motus_reference_self_check
  COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/tests/reference/upstream_motus.py --self-check --wam $<TARGET_FILE:wam>)
set_tests_properties(motus_reference_self_check PROPERTIES TIMEOUT 300)

# `wam label` against the paper's formulas recomputed in float64 PyTorch on the same model and noise
# (tests/reference/labels_reference.py): tiny and small students and a tiny teacher-only model.
add_test(NAME labels_pytorch
  COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/tests/reference/labels_test.py --wam $<TARGET_FILE:wam>)
set_tests_properties(labels_pytorch PROPERTIES TIMEOUT 900)

# scripts/train-scheduler (docs/labels.md) on tiny labels: losses and plot, the engine's names, the engine's
# predictions against PyTorch's after `wam calibrate --scheduler`, a teacher-only model made adaptive.
add_test(NAME train_scheduler
  COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/tests/scripts/train_scheduler_test.py --wam $<TARGET_FILE:wam>)
set_tests_properties(train_scheduler PROPERTIES TIMEOUT 900)

# scripts/import-fastwam (docs/import-fastwam.md) on tiny checkpoints in upstream's layout
# (tests/reference/make_release_fixture.py): every output rule and every refusal, text-cache entries (--into) and
# `wam run --instruction` on them.
add_test(NAME import_fastwam
  COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/tests/scripts/import_fastwam_test.py --wam $<TARGET_FILE:wam>)
set_tests_properties(import_fastwam PROPERTIES TIMEOUT 600)

# scripts/embed-instructions up to the model (which is not here): prompts, hashes and entry names, refusals, and
# that every missing piece (transformers, FastWAM, the model files) is named.
add_test(NAME embed_instructions
  COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/tests/scripts/embed_instructions_test.py)
set_tests_properties(embed_instructions PROPERTIES TIMEOUT 300)

# scripts/import-fastwam vae (docs/import-fastwam.md): Wan2.2_VAE.pth state dicts in upstream's layouts into the
# safetensors file `wam convert --vae` reads; every refusal.
add_test(NAME import_fastwam_vae
  COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/tests/scripts/import_fastwam_vae_test.py --wam $<TARGET_FILE:wam>)
set_tests_properties(import_fastwam_vae PROPERTIES TIMEOUT 600)

# The released checkpoints end to end: a tiny checkpoint in upstream's layout through scripts/import-fastwam,
# wam convert and wam run --policy fixed:K (K = 1, 2, 4, 10; RoboTwin and LIBERO), against an independent
# PyTorch implementation of upstream's infer_action (tests/reference/upstream_fastwam.py).
add_test(NAME release_end_to_end
  COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/tests/reference/release_end_to_end_test.py $<TARGET_FILE:wam> ${CMAKE_SOURCE_DIR})
set_tests_properties(release_end_to_end PROPERTIES TIMEOUT 600)

# The camera canvas (runtime/canvas.h, pil_resize.h, image_file.h): worked cases, layouts and errors here; byte
# for byte against Debian's Pillow and upstream's deployment code in tests/reference/canvas_test.py, through
# `wam canvas` and pil_resize_probe (decode + resize of image files).
wam_test(canvas_test
  SOURCES runtime/pil_resize_test.cpp runtime/canvas_test.cpp runtime/image_file_test.cpp
  LIBS wam_runtime wam_opencv_core wam_opencv_imgcodecs)
add_executable(pil_resize_probe runtime/pil_resize_probe.cpp)
target_link_libraries(pil_resize_probe PRIVATE wam_runtime)
add_test(NAME canvas_pil_exact
  COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/tests/reference/canvas_test.py --wam $<TARGET_FILE:wam> --probe $<TARGET_FILE:pil_resize_probe>)
set_tests_properties(canvas_pil_exact PROPERTIES TIMEOUT 600)

# Camera images to obs_latent (issue 21): `wam convert --vae`, `wam encode` and `wam run --images` on tiny exports of
# both tasks, against upstream's Pillow canvas and upstream's Wan2.2 VAE encoder restated in float64
# (tests/reference/upstream_wan_vae.py), the errors, and the replay of a `wam run --images` output.
add_test(NAME vae_end_to_end
  COMMAND /usr/bin/python3 ${CMAKE_SOURCE_DIR}/tests/reference/vae_end_to_end_test.py --wam $<TARGET_FILE:wam>)
set_tests_properties(vae_end_to_end PROPERTIES TIMEOUT 600)

wam_test(plan_test
  SOURCES engine/plan_test.cpp
  LIBS wam_runtime)

wam_test(vae_encoder_test SOURCES runtime/vae_encoder_test.cpp LIBS wam_runtime)

wam_test(bundle_test
  SOURCES runtime/bundle_test.cpp runtime/convert_streaming_test.cpp
  LIBS wam_runtime)

# Its own binary: it replaces the global operator new to count allocations.
wam_test(plan_allocation_test
  SOURCES engine/plan_allocation_test.cpp
  LIBS wam_runtime)

# The gate baseline's metrics (runtime/gate.h), with the numpy reference's golden (goldens/gate.safetensors).
wam_test(gate_test
  SOURCES runtime/gate_test.cpp
  LIBS wam_runtime nlohmann_json::nlohmann_json)

# Its own binary: it replaces the global operator new to count allocations while recording.
wam_test(profiler_test
  SOURCES engine/profiler_test.cpp
  LIBS wam_importer wam_engine nlohmann_json::nlohmann_json)

# Its own binary: it replaces the global operator new to count allocations.
wam_test(gate_allocation_test
  SOURCES runtime/gate_allocation_test.cpp
  LIBS wam_runtime)

# The embedding API on a bundle: concurrent sessions, zero allocations per call (its own binary: it
# replaces the global operator new).
wam_test(session_test
  SOURCES runtime/session_test.cpp
  LIBS wam_runtime)

# Teacher-only models (no adapter, interval branch or scheduler): import, compile, fixed:K = Euler, the APIs.
wam_test(teacher_only_test
  SOURCES runtime/teacher_only_test.cpp
  LIBS wam_runtime nlohmann_json::nlohmann_json)

# The C ABI (include/wam/wam.h, runtime/c_api.cpp), called from C++ the way a C caller would.
wam_test(c_api_test
  SOURCES runtime/c_api_test.cpp
  LIBS wam_runtime)

# Reliability (docs/reliability.md): `wam convert --check-weights` end to end.
wam_test(check_weights_test
  SOURCES tools/check_weights_test.cpp
  LIBS wam_runtime nlohmann_json::nlohmann_json)
add_dependencies(check_weights_test wam)
target_compile_definitions(check_weights_test PRIVATE WAM_CLI="$<TARGET_FILE:wam>")

# Reliability: files of an export confined to its directory (importer/confined_path.h).
wam_test(confined_path_test
  SOURCES importer/confined_path_test.cpp
  LIBS wam_importer)

# Reliability: `wam convert` killed part way leaves no partial output and the previous bundle intact.
wam_test(interrupted_convert_test
  SOURCES tools/interrupted_convert_test.cpp
  LIBS wam_runtime)
add_dependencies(interrupted_convert_test wam)
target_compile_definitions(interrupted_convert_test PRIVATE WAM_CLI="$<TARGET_FILE:wam>")

# Reliability: the fuzz targets' corpora and findings replayed through the targets' code (fuzz/replay.cmake),
# and each finding pinned to its error.
include(${CMAKE_SOURCE_DIR}/fuzz/replay.cmake)
wam_test(fuzz_findings_test
  SOURCES fuzz/fuzz_findings_test.cpp
  LIBS wam_runtime wam_fuzz_util nlohmann_json::nlohmann_json)

# Reliability: damaged and hostile bundles are refused at load.
wam_test(bundle_damage_test
  SOURCES runtime/bundle_damage_test.cpp
  LIBS wam_runtime nlohmann_json::nlohmann_json)

# Reliability: RSS stays flat over a long control loop (scripts/soak with wam-soak; 3000 calls on tiny here,
# 10000 on tiny and small in docs/reliability.md).
add_test(NAME soak_rss_flat COMMAND ${CMAKE_SOURCE_DIR}/scripts/soak 3000)
set_tests_properties(soak_rss_flat PROPERTIES ENVIRONMENT "WAM_SOAK_NO_BUILD=1;WAM_BUILD_DIR=${CMAKE_BINARY_DIR};WAM_SOAK_PRESETS=tiny" TIMEOUT 600)

# Reliability: duplicate keys and nesting depth in every JSON the importer reads.
wam_test(strict_json_test
  SOURCES importer/strict_json_test.cpp
  LIBS wam_importer)

# Reliability: no check hides behind an assert (gone in Release) and nothing aborts the embedding process.
add_test(NAME no_assert_in_engine COMMAND ${CMAKE_COMMAND} -DROOT=${CMAKE_SOURCE_DIR} -P ${CMAKE_SOURCE_DIR}/tests/no_assert.cmake)
