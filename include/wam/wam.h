/* The C ABI of the embedding API (wam/wam.hpp): opaque handles, status codes, caller-owned buffers.
 *
 * A caller may rely on:
 * - No function aborts or lets an exception out: every failure returns a status other than WAM_OK, and
 *   wam_last_error() gives its message (it names the file, the tensor or the field), per thread.
 * - A NULL handle, output pointer or data pointer (with a non-zero count) is WAM_ERROR_INVALID_ARGUMENT.
 * - A wam_model is read-only once loaded and may be shared by sessions on any threads. A wam_session runs one
 *   call at a time: use one session per thread. A session keeps its model alive, so wam_model_free may come
 *   before or after wam_session_free.
 * - After its first call, wam_session_run makes no heap allocation on success.
 * Every tensor is row-major float32 (bytes for the masks and frames); its shape is in wam_model_info and
 * docs/run-io.md. docs/embedding.md walks through a control loop; examples/embed/ is one.
 */
#ifndef WAM_WAM_H
#define WAM_WAM_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

typedef struct wam_model wam_model;
typedef struct wam_session wam_session;

typedef enum wam_status {
  WAM_OK = 0,
  WAM_ERROR_INVALID_ARGUMENT, /* a NULL pointer, an unknown policy / ISA, a bad option, a policy the model cannot run */
  WAM_ERROR_IO,               /* the bundle file is missing, unreadable or not a regular file */
  WAM_ERROR_FORMAT,           /* the file is readable but not a valid bundle for this engine */
  WAM_ERROR_SHAPE,            /* a buffer's element count does not match the model's shape for it */
  WAM_ERROR_VALUE,            /* a non-finite (or beyond +-1e18) input, or a non-finite action */
  WAM_ERROR_INTERNAL,         /* out of memory, or an engine failure no argument explains */
  WAM_ERROR_RESOURCE          /* the system refused what a load option asked for: a lock_weights beyond RLIMIT_MEMLOCK */
} wam_status;

/* "ok", "invalid argument", "io", "format", "shape", "value", "internal", "resource"; "unknown" for anything else. */
const char* wam_status_name(wam_status status);

/* The message of the last failing call on this thread ("" if none has failed). A successful call leaves it
 * as it was. The pointer is valid until the next failing call on this thread. */
const char* wam_last_error(void);

typedef struct wam_model_info {
  int64_t horizon, action_dim;                  /* noise, action, action_normalized, preview: [horizon, action_dim] */
  int64_t text_len, text_dim;                   /* text [text_len, text_dim]; text_mask [text_len] */
  int64_t proprio_dim;                          /* state [proprio_dim] */
  int64_t latent_channels, latent_h, latent_w;  /* obs_latent [latent_channels, 1, latent_h, latent_w] */
  size_t budget_count;                          /* the scheduler's budgets (rows of benefit) */
  const int* budgets;
  size_t compiled_budget_count;                 /* the budgets this bundle can run */
  const int* compiled_budgets;
  size_t modality_count;                        /* risk [modality_count]; benefit [budget_count, modality_count] */
  const char* const* modalities;
  int has_gate;                                 /* 1: the "gate" policy can run */
  const char* isa;                              /* the kernels bound at load: portable, avx2, avx512, ... */
  int threads;                                  /* threads of each session's pool */
  int has_scheduler;                            /* 1: the "adaptive" policy can run */
  int teacher_only;                             /* 1: the base model alone (no interval branch, no scheduler) */
  const char* default_policy;                   /* what a NULL policy runs: "adaptive", or "fixed:K" without a scheduler */
  int has_encoder;                              /* 1: camera images can replace obs_latent (wam_inputs.images) */
  int64_t canvas_height, canvas_width;          /* the canvas the images make (0 without one) */
  size_t camera_count;                          /* the images, in this order (observation.canvas.cameras) */
  const char* const* cameras;
} wam_model_info;

/* Maps and validates the bundle (.wamb) at `path` and binds the kernels. `isa`: NULL or "" = the best this CPU
 * runs (or $WAM_ISA), else portable | avx2 | avx512 | avx512bf16 | amx. `threads`: per session, 0 = the
 * machine's cores. On success *out is a model to release with wam_model_free; on failure *out is NULL. */
wam_status wam_model_load(const char* path, const char* isa, int threads, wam_model** out);

/* The load options of wam_model_load_with_options. A zero-initialized struct (or a NULL pointer) is the
 * defaults: the best ISA, the machine's cores, weights not locked. */
typedef struct wam_model_options {
  const char* isa;    /* as wam_model_load's `isa` */
  int threads;        /* as wam_model_load's `threads` */
  int lock_weights;   /* nonzero: also lock the bundle's pages in memory (mlock), so that memory pressure cannot
                         page the weights out between calls. A lock the system refuses (an RLIMIT_MEMLOCK below
                         the bundle's size, without CAP_IPC_LOCK) is WAM_ERROR_RESOURCE, its message naming the
                         file, the bytes asked for and the limit; *out is then NULL and nothing stays locked. */
} wam_model_options;

/* wam_model_load with options: wam_model_load(path, isa, threads, out) is this with {isa, threads, 0}. The
 * options are checked before the file is read (INVALID_ARGUMENT), then the bundle (IO, FORMAT), then the lock
 * (RESOURCE). */
wam_status wam_model_load_with_options(const char* path, const wam_model_options* options, wam_model** out);
void wam_model_free(wam_model* model); /* NULL is a no-op */

/* Fills *info. Its pointers point into the model and stay valid until wam_model_free. */
wam_status wam_model_get_info(const wam_model* model, wam_model_info* info);

/* A session: the arenas, thread pool and scratch of one caller. On failure *out is NULL. */
wam_status wam_session_create(const wam_model* model, wam_session** out);
void wam_session_free(wam_session* session); /* NULL is a no-op */

/* Inputs: caller memory, read during the call only. Counts are elements (floats or bytes). */
/* One camera frame in caller memory: 8-bit RGB, `height` rows of `width` pixels, rows `row_stride` bytes apart. */
typedef struct wam_camera_image {
  const uint8_t* rgb;
  int64_t height, width, row_stride;
} wam_camera_image;

typedef struct wam_inputs {
  const float* noise;       size_t noise_count;       /* [horizon, action_dim], x_1 ~ N(0, I) */
  const float* text;        size_t text_count;        /* [text_len, text_dim] instruction embeddings */
  const uint8_t* text_mask; size_t text_mask_count;   /* [text_len], nonzero = valid; NULL and 0 = all valid */
  const float* state;       size_t state_count;       /* [proprio_dim] in robot units */
  const float* obs_latent;  size_t obs_latent_count;  /* [latent_channels, 1, latent_h, latent_w] */
  const uint8_t* frames;    size_t frames_count;      /* [3, frame_height, frame_width, 3] RGB, oldest first;
                                                         the "gate" policy only, else NULL and 0 */
  int64_t frame_height, frame_width;
  /* Or, instead of obs_latent (then NULL and 0), the camera frames, one per camera in wam_model_info.cameras'
   * order (a bundle converted with --vae): the call builds the canvas and encodes it first. */
  const wam_camera_image* images; size_t image_count;
} wam_inputs;

/* Outputs: `action` is required; an optional buffer with NULL and 0 is not written. */
typedef struct wam_outputs {
  float* action;            size_t action_count;             /* [horizon, action_dim] in robot units */
  float* action_normalized; size_t action_normalized_count;  /* [horizon, action_dim]: the denoised x_0 */
  float* preview;           size_t preview_count;            /* [horizon, action_dim]: x0_hat = x_1 - u(x_1, 1, 0) */
  float* risk;              size_t risk_count;               /* [modality_count] (adaptive; zeros otherwise) */
  float* benefit;           size_t benefit_count;            /* [budget_count, modality_count] (adaptive; zeros otherwise) */

  /* Written by every successful call. */
  int budget;            /* K run */
  int requested_budget;  /* K the policy chose before the deadline */
  int deadline_lowered;  /* 1: budget < requested_budget because of deadline_ms */
  int evaluations;       /* denoiser evaluations made */
  double prologue_ms, scheduler_ms, call_ms;
  int instruction_reused;  /* 1: the instruction's stage was kept from this session's previous call (same text) */
  double instruction_ms;   /* the part of prologue_ms spent computing the instruction's stage (0 if kept) */
  /* Calls with images: optional buffers for what they computed, and the time of each part (in call_ms). */
  uint8_t* canvas;         size_t canvas_count;              /* [canvas_height, canvas_width, 3] */
  float* obs_latent;       size_t obs_latent_count;          /* [latent_channels, 1, latent_h, latent_w] */
  double canvas_ms, encoder_ms;
} wam_outputs;

/* A zero-initialized struct (or a NULL pointer) is the defaults: the model's default policy (adaptive, or
 * fixed:K for a model without a scheduler), no deadline, checked values. */
typedef struct wam_run_options {
  const char* policy;    /* NULL or "default" = the model's (wam_model_info.default_policy), "adaptive", "fixed:K" or "gate" */
  double deadline_ms;    /* > 0: run only budgets whose latency measured on this machine fits */
  int allow_nonfinite;   /* nonzero: skip the NaN / Inf / overflow checks of inputs and the action */
  int recompute_instruction;  /* nonzero: recompute the instruction's stage even if the text is the previous call's
                                 (outputs are bitwise equal either way; docs/fastwam.md) */
} wam_run_options;

/* One policy call. Checks in this order, stopping at the first failure: NULL pointers and the options
 * (INVALID_ARGUMENT), every buffer's count (SHAPE, naming the tensor), the inputs' values (VALUE, naming the
 * tensor and index); then runs (INVALID_ARGUMENT if the policy cannot run on this model, VALUE for a
 * non-finite action). The output buffers' contents are unspecified after a failure. */
wam_status wam_session_run(wam_session* session, const wam_inputs* inputs, wam_outputs* outputs, const wam_run_options* options);

#ifdef __cplusplus
}
#endif

#endif /* WAM_WAM_H */
