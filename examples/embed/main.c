/* A robot's control loop on the C ABI (wam/wam.h): load a bundle, then at a fixed rate run one policy call per
 * tick with fresh noise and fixed observations, and print what each call did.
 *
 *   embed BUNDLE.wamb [CALLS=20] [POLICY=adaptive] [RATE_HZ=10]
 *
 * The tick period is also the call's deadline: the engine lowers the budget K when the measured step latency
 * says K would not fit, and a call that still takes longer than the period is reported as missed.
 * Exits 1 with the engine's message on any error. */
#define _POSIX_C_SOURCE 200809L

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "wam/wam.h"

static int check(wam_status status, const char* what) {
  if (status == WAM_OK) return 0;
  fprintf(stderr, "embed: error: %s: %s (%s)\n", what, wam_last_error(), wam_status_name(status));
  return 1;
}

/* Standard normals from splitmix64 and Box-Muller: the loop's noise x_1 ~ N(0, I) and its fake observations. */
static uint64_t next_random(uint64_t* state) {
  uint64_t z = (*state += 0x9E3779B97F4A7C15ull);
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
  return z ^ (z >> 31);
}

static void fill_normal(float* out, size_t count, uint64_t* state) {
  const double two_pi = 6.283185307179586;
  for (size_t i = 0; i < count; i += 2) {
    const double u1 = ((double)(next_random(state) >> 11) + 1.0) / 9007199254740993.0; /* (0, 1] */
    const double u2 = (double)(next_random(state) >> 11) / 9007199254740992.0;
    const double r = sqrt(-2.0 * log(u1));
    out[i] = (float)(r * cos(two_pi * u2));
    if (i + 1 < count) out[i + 1] = (float)(r * sin(two_pi * u2));
  }
}

static double now_ms(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return (double)t.tv_sec * 1e3 + (double)t.tv_nsec / 1e6;
}

static void sleep_until_ms(double deadline) {
  struct timespec t;
  t.tv_sec = (time_t)(deadline / 1e3);
  t.tv_nsec = (long)((deadline - (double)t.tv_sec * 1e3) * 1e6);
  while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &t, NULL) != 0) {
  }
}

static float* buffer(size_t count) {
  float* p = calloc(count ? count : 1, sizeof(float));
  if (!p) {
    fprintf(stderr, "embed: error: out of memory\n");
    exit(1);
  }
  return p;
}

int main(int argc, char** argv) {
  if (argc < 2 || argc > 5) {
    fprintf(stderr, "usage: %s BUNDLE.wamb [CALLS=20] [POLICY=adaptive] [RATE_HZ=10]\n", argv[0]);
    return 2;
  }
  const int calls = argc > 2 ? atoi(argv[2]) : 20;
  const char* policy = argc > 3 ? argv[3] : "adaptive";
  const double rate_hz = argc > 4 ? atof(argv[4]) : 10.0;
  if (calls < 1 || !(rate_hz > 0)) {
    fprintf(stderr, "embed: error: CALLS must be a positive integer and RATE_HZ a positive number\n");
    return 2;
  }
  const double period_ms = 1e3 / rate_hz;

  wam_model* model = NULL;
  if (check(wam_model_load(argv[1], NULL, 0, &model), "load")) return 1;
  wam_model_info info;
  if (check(wam_model_get_info(model, &info), "info")) return 1;
  printf("model %s: horizon %lld, action_dim %lld, isa %s, %d threads, %zu budgets\n", argv[1], (long long)info.horizon,
         (long long)info.action_dim, info.isa, info.threads, info.budget_count);

  /* Fixed observations (a real robot would refresh text embeddings, state and latents from its sensors). */
  const size_t chunk = (size_t)(info.horizon * info.action_dim);
  const size_t text_count = (size_t)(info.text_len * info.text_dim);
  const size_t latent_count = (size_t)(info.latent_channels * info.latent_h * info.latent_w);
  float* noise = buffer(chunk);
  float* text = buffer(text_count);
  float* state = buffer((size_t)info.proprio_dim);
  float* obs_latent = buffer(latent_count);
  float* action = buffer(chunk);
  uint64_t random = 20240601u;
  fill_normal(text, text_count, &random);
  fill_normal(state, (size_t)info.proprio_dim, &random);
  fill_normal(obs_latent, latent_count, &random);

  wam_session* session = NULL;
  if (check(wam_session_create(model, &session), "session")) return 1;

  wam_inputs in;
  memset(&in, 0, sizeof in);
  in.noise = noise, in.noise_count = chunk;
  in.text = text, in.text_count = text_count;
  in.state = state, in.state_count = (size_t)info.proprio_dim;
  in.obs_latent = obs_latent, in.obs_latent_count = latent_count;
  wam_outputs out;
  memset(&out, 0, sizeof out);
  out.action = action, out.action_count = chunk;
  wam_run_options options;
  memset(&options, 0, sizeof options);
  options.policy = policy;
  options.deadline_ms = period_ms;

  int missed = 0;
  double next_tick = now_ms();
  for (int i = 0; i < calls; ++i) {
    sleep_until_ms(next_tick);
    fill_normal(noise, chunk, &random); /* fresh x_1 every call */
    const double start = now_ms();
    if (check(wam_session_run(session, &in, &out, &options), "run")) return 1;
    const double latency = now_ms() - start;
    const int miss = latency > period_ms;
    missed += miss;
    printf("call %3d: budget %2d (requested %2d%s), evaluations %2d, latency %8.3f ms, action[0] %+.4f, deadline %s\n", i,
           out.budget, out.requested_budget, out.deadline_lowered ? ", lowered" : "", out.evaluations, latency,
           (double)action[0], miss ? "MISSED" : "met");
    next_tick += period_ms;
    if (next_tick < now_ms()) next_tick = now_ms(); /* after an overrun, restart the ticks rather than burst */
  }
  printf("%d calls at %.1f Hz, policy %s: %d missed the %.1f ms deadline\n", calls, rate_hz, policy, missed, period_ms);

  wam_session_free(session);
  wam_model_free(model);
  free(noise), free(text), free(state), free(obs_latent), free(action);
  return 0;
}
