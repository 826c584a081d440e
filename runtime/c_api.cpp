// The C ABI (wam/wam.h) over the embedding API (wam/wam.hpp). No exception leaves a function here: each body
// runs under `guarded`, which turns it into a status and the thread's last error message.
//
// wam::Error has no kind, so a status comes from the stage that threw, not from the message: load options ->
// INVALID_ARGUMENT, Model::load -> IO if the path cannot be opened as a regular file, else FORMAT, then the lock
// of lock_weights (made here, after Model::load, so that its refusal is told from a bad file) -> RESOURCE; a run checks
// sizes (check_call with values off) -> SHAPE, then values (check_call) -> VALUE, then runs -> INVALID_ARGUMENT,
// then the action's values -> VALUE.
#include "wam/wam.h"

#include <cstddef>

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cmath>
#include <cstring>
#include <memory>
#include <new>
#include <string>
#include <type_traits>
#include <vector>

#include "base/error.h"
#include "kernels/kernels.h"
#include "runtime/call_io.h"
#include "runtime/engine_runner.h"
#include "wam/wam.hpp"

struct wam_model {
  std::shared_ptr<const wam::Model> model;
  std::vector<const char*> modalities;  // c_str() of model->info().modalities
  std::vector<const char*> cameras;     // and of its cameras
};

struct wam_session {
  std::shared_ptr<const wam::Model> model;  // keeps the model alive after wam_model_free
  wam::Session session;
  wam::Outputs outputs;  // the C++ outputs of every call: step_ms keeps its capacity, so no allocation per call
};

namespace {

thread_local std::string last_error;

// A failure whose status is already known; `guarded` reports it as is.
struct Failure {
  wam_status status;
  std::string message;
};

// Runs `body`; a wam::Error from it becomes a Failure with `status`.
template <class F>
auto as(wam_status status, F&& body) -> decltype(body()) {
  try {
    return body();
  } catch (const wam::Error& e) {
    throw Failure{status, e.what()};
  }
}

[[noreturn]] void invalid(const std::string& message) { throw Failure{WAM_ERROR_INVALID_ARGUMENT, message}; }

// Runs `body` (which returns nothing) and turns whatever it throws into a status: a plain wam::Error is
// INVALID_ARGUMENT (a caller's mistake no stage claimed), anything else INTERNAL.
template <class F>
wam_status guarded(F&& body) noexcept {
  try {
    try {
      body();
      return WAM_OK;
    } catch (const Failure& f) {
      last_error = f.message;
      return f.status;
    } catch (const wam::Error& e) {
      last_error = e.what();
      return WAM_ERROR_INVALID_ARGUMENT;
    } catch (const std::bad_alloc&) {
      last_error = "out of memory";
      return WAM_ERROR_INTERNAL;
    } catch (const std::exception& e) {
      last_error = wam::cat("internal error: ", e.what());
      return WAM_ERROR_INTERNAL;
    } catch (...) {
      last_error = "internal error: an unknown exception";
      return WAM_ERROR_INTERNAL;
    }
  } catch (...) {  // assigning the message itself ran out of memory
    return WAM_ERROR_INTERNAL;
  }
}

// Whether `path` opens for reading as a regular file: what tells an IO failure of a load from a FORMAT one.
bool readable_regular_file(const char* path) {
  const int fd = ::open(path, O_RDONLY | O_CLOEXEC | O_NONBLOCK);  // O_NONBLOCK: a FIFO must not block here
  if (fd < 0) return false;
  struct stat info;
  const bool regular = ::fstat(fd, &info) == 0 && S_ISREG(info.st_mode);
  ::close(fd);
  return regular;
}

template <class T>
std::span<T> view(T* data, size_t count, const char* name) {
  if (!data && count > 0) invalid(wam::cat(name, ": NULL data with a count of ", count));
  return data ? std::span<T>(data, count) : std::span<T>();
}

// The C frame is the C++ one, field for field, so the images pass as they are.
static_assert(sizeof(wam_camera_image) == sizeof(wam::CameraImage) && offsetof(wam_camera_image, rgb) == offsetof(wam::CameraImage, rgb) &&
              offsetof(wam_camera_image, height) == offsetof(wam::CameraImage, height) &&
              offsetof(wam_camera_image, width) == offsetof(wam::CameraImage, width) &&
              offsetof(wam_camera_image, row_stride) == offsetof(wam::CameraImage, row_stride));

wam::Inputs to_inputs(const wam_inputs& in) {
  wam::Inputs v;
  v.noise = view(in.noise, in.noise_count, "noise");
  v.text = view(in.text, in.text_count, "text");
  v.text_mask = view(in.text_mask, in.text_mask_count, "text_mask");
  v.state = view(in.state, in.state_count, "state");
  v.obs_latent = view(in.obs_latent, in.obs_latent_count, "obs_latent");
  v.frames = view(in.frames, in.frames_count, "frames");
  v.frame_height = in.frame_height;
  v.frame_width = in.frame_width;
  const auto images = view(in.images, in.image_count, "images");
  v.images = {reinterpret_cast<const wam::CameraImage*>(images.data()), images.size()};
  return v;
}

void to_outputs(const wam_outputs& out, wam::Outputs& v) {
  if (!out.action) invalid("action: the output buffer is required (NULL)");
  v.action = view(out.action, out.action_count, "action");
  v.action_normalized = view(out.action_normalized, out.action_normalized_count, "action_normalized");
  v.preview = view(out.preview, out.preview_count, "preview");
  v.risk = view(out.risk, out.risk_count, "risk");
  v.benefit = view(out.benefit, out.benefit_count, "benefit");
  v.canvas = view(out.canvas, out.canvas_count, "canvas");
  v.obs_latent = view(out.obs_latent, out.obs_latent_count, "obs_latent (output)");
}

wam::RunOptions to_options(const wam_run_options* options) {
  wam::RunOptions o;
  if (!options) return o;
  if (options->policy) o.policy = as(WAM_ERROR_INVALID_ARGUMENT, [&] { return wam::Policy::parse(options->policy); });
  if (!std::isfinite(options->deadline_ms) || options->deadline_ms < 0)
    invalid(wam::cat("deadline_ms: expected 0 (none) or a positive number of milliseconds, got ", options->deadline_ms));
  o.deadline_ms = options->deadline_ms;
  o.allow_nonfinite = options->allow_nonfinite != 0;
  o.reuse_instruction = options->recompute_instruction == 0;
  return o;
}

// wam_model_load and wam_model_load_with_options; `function` names the caller in its NULL-pointer messages.
wam_status load_model(const char* function, const char* path, const wam_model_options& in, wam_model** out) {
  if (out) *out = nullptr;
  return guarded([&] {
    if (!out) invalid(wam::cat(function, ": out is NULL"));
    if (!path) invalid(wam::cat(function, ": path is NULL"));
    wam::ModelOptions options;
    options.isa = in.isa ? in.isa : "";
    options.threads = in.threads;
    if (in.threads < 0) invalid(wam::cat("threads: expected 0 (the machine's cores) or a positive number, got ", in.threads));
    // The ISA is settled before the file is read, so that its errors are not taken for the file's.
    as(WAM_ERROR_INVALID_ARGUMENT, [&] {
      std::optional<wam::kernels::Isa> forced;
      if (!options.isa.empty()) {
        forced = wam::kernels::isa_from_name(options.isa);
        if (!forced) wam::fail("isa: unknown ISA '", options.isa, "' (expected portable, avx2, avx512, avx512bf16 or amx)");
      }
      wam::kernels::choose_isa(forced);
    });
    auto model = std::make_unique<wam_model>();
    try {
      model->model = wam::Model::load(path, options);  // lock_weights stays off: the lock is its own stage below
    } catch (const wam::Error& e) {
      throw Failure{readable_regular_file(path) ? WAM_ERROR_FORMAT : WAM_ERROR_IO, e.what()};
    }
    // ModelOptions::lock_weights locks the same mapping inside the load (SafetensorsFile::lock); here a refusal
    // is a RESOURCE status, and the model it leaves is freed (munmap), so nothing stays locked.
    if (in.lock_weights) as(WAM_ERROR_RESOURCE, [&] { model->model->engine().bundle().lock(); });
    for (const std::string& m : model->model->info().modalities) model->modalities.push_back(m.c_str());
    for (const std::string& c : model->model->info().cameras) model->cameras.push_back(c.c_str());
    *out = model.release();
  });
}

}  // namespace

extern "C" {

const char* wam_status_name(wam_status status) {
  // A C caller may pass any int; loading an enum outside its enumerators is undefined in C++ (UBSan: "load of
  // value 99, which is not a valid value for type 'wam_status'"), so the value is read as its integer.
  std::underlying_type_t<wam_status> code;
  std::memcpy(&code, &status, sizeof code);
  switch (code) {
    case WAM_OK: return "ok";
    case WAM_ERROR_INVALID_ARGUMENT: return "invalid argument";
    case WAM_ERROR_IO: return "io";
    case WAM_ERROR_FORMAT: return "format";
    case WAM_ERROR_SHAPE: return "shape";
    case WAM_ERROR_VALUE: return "value";
    case WAM_ERROR_INTERNAL: return "internal";
    case WAM_ERROR_RESOURCE: return "resource";
  }
  return "unknown";
}

const char* wam_last_error(void) { return last_error.c_str(); }

wam_status wam_model_load(const char* path, const char* isa, int threads, wam_model** out) {
  wam_model_options options{};
  options.isa = isa;
  options.threads = threads;
  return load_model("wam_model_load", path, options, out);
}

wam_status wam_model_load_with_options(const char* path, const wam_model_options* options, wam_model** out) {
  return load_model("wam_model_load_with_options", path, options ? *options : wam_model_options{}, out);
}

void wam_model_free(wam_model* model) { delete model; }

wam_status wam_model_get_info(const wam_model* model, wam_model_info* info) {
  return guarded([&] {
    if (!model) invalid("wam_model_get_info: model is NULL");
    if (!info) invalid("wam_model_get_info: info is NULL");
    const wam::ModelInfo& m = model->model->info();
    *info = wam_model_info{};
    info->horizon = m.horizon;
    info->action_dim = m.action_dim;
    info->text_len = m.text_len;
    info->text_dim = m.text_dim;
    info->proprio_dim = m.proprio_dim;
    info->latent_channels = m.latent_channels;
    info->latent_h = m.latent_h;
    info->latent_w = m.latent_w;
    info->budget_count = m.budgets.size();
    info->budgets = m.budgets.data();
    info->compiled_budget_count = m.compiled_budgets.size();
    info->compiled_budgets = m.compiled_budgets.data();
    info->modality_count = model->modalities.size();
    info->modalities = model->modalities.data();
    info->has_gate = m.has_gate ? 1 : 0;
    info->isa = m.isa.c_str();
    info->threads = m.threads;
    info->has_scheduler = m.has_scheduler ? 1 : 0;
    info->teacher_only = m.teacher_only ? 1 : 0;
    info->default_policy = m.default_policy.c_str();
    info->has_encoder = m.has_encoder ? 1 : 0;
    info->canvas_height = m.canvas_height;
    info->canvas_width = m.canvas_width;
    info->camera_count = model->cameras.size();
    info->cameras = model->cameras.data();
  });
}

wam_status wam_session_create(const wam_model* model, wam_session** out) {
  if (out) *out = nullptr;
  return guarded([&] {
    if (!out) invalid("wam_session_create: out is NULL");
    if (!model) invalid("wam_session_create: model is NULL");
    *out = new wam_session{model->model, wam::Session(model->model), {}};
  });
}

void wam_session_free(wam_session* session) { delete session; }

wam_status wam_session_run(wam_session* session, const wam_inputs* inputs, wam_outputs* outputs, const wam_run_options* options) {
  return guarded([&] {
    if (!session) invalid("wam_session_run: session is NULL");
    if (!inputs) invalid("wam_session_run: inputs is NULL");
    if (!outputs) invalid("wam_session_run: outputs is NULL");
    const wam::RunOptions checked = to_options(options);
    const wam::Inputs in = to_inputs(*inputs);
    wam::Outputs& out = session->outputs;
    to_outputs(*outputs, out);
    const wam::ModelConfig& config = session->model->engine().config();
    wam::RunOptions unchecked = checked;
    unchecked.allow_nonfinite = true;  // check_call then checks sizes (and the options) only
    as(WAM_ERROR_SHAPE, [&] { wam::check_call(config, in, out, unchecked); });
    if (!checked.allow_nonfinite) as(WAM_ERROR_VALUE, [&] { wam::check_call(config, in, out, checked); });
    // The inputs' values are checked: the run skips them, and the action's check comes after as a VALUE.
    session->session.run(in, out, unchecked);
    if (!checked.allow_nonfinite) as(WAM_ERROR_VALUE, [&] { wam::check_finite("action", out.action.data(), out.action.size()); });
    outputs->budget = out.budget;
    outputs->requested_budget = out.requested_budget;
    outputs->deadline_lowered = out.deadline_lowered ? 1 : 0;
    outputs->evaluations = out.evaluations;
    outputs->prologue_ms = out.prologue_ms;
    outputs->instruction_reused = out.instruction_reused ? 1 : 0;
    outputs->instruction_ms = out.instruction_ms;
    outputs->scheduler_ms = out.scheduler_ms;
    outputs->call_ms = out.call_ms;
    outputs->canvas_ms = out.canvas_ms;
    outputs->encoder_ms = out.encoder_ms;
  });
}

}  // extern "C"
