// `wam bench --plot`: call latency against budget K (drawn with OpenCV), with what a reader needs to judge it:
// - each fixed budget: a bar stacking the p50, over its calls, of the canvas and the image encoder (calls with
//   camera images, `wam bench --images`), the prologue, the steps (the sum of a call's denoiser evaluations) and
//   the scheduler (where the row runs one), from the bottom up; across it a tick at the p50 call latency
//   (a gap above the bar is the call's time outside these parts) with its p10-p90 spread as a whisker, and a
//   band and a line joining the budgets' p10-p90 and p50;
// - each policy: a point at its mean budget and p50 call latency, with the p10-p90 spread of its calls'
//   latency (vertical) and of the budgets they ran (horizontal); its parts at p50 in the legend;
// - a legend, axes with ticks (K; ms), and a caption: the host (CPU model, ISA, threads), the bundle (file
//   name, GEMM weight dtype, size) and how the rows ran (interleaved call by call, calls per row).
#pragma once

#include <cstdint>
#include <string>
#include <vector>

namespace wam {

// One timed call of a row.
struct PlotCall {
  int budget = 0;           // K run
  double call_ms = 0;       // the whole call
  double prologue_ms = 0;
  double steps_ms = 0;      // the sum of its denoiser evaluations (Outputs::step_ms; the preview included)
  double scheduler_ms = 0;  // 0 where the row runs no scheduler
  double canvas_ms = 0;     // building the camera canvas (calls with images; 0 otherwise)
  double encoder_ms = 0;    // the VAE encoder on it (calls with images; 0 otherwise)
};

struct PlotRow {
  std::string label;   // "fixed:4", "adaptive", "gate"
  bool fixed = false;  // a fixed budget (a bar at its K) or a policy (a point at its mean budget)
  std::vector<PlotCall> calls;
};

// What the caption says.
struct PlotContext {
  std::string cpu;  // the host's CPU model (host_cpu_model())
  std::string isa;
  int threads = 0;
  std::string bundle;      // the bundle's file name
  std::string gemm_dtype;  // its GEMM weights: "f32" or "bf16"
  uint64_t bundle_bytes = 0;
  int calls = 0, warmup = 0;  // timed and warm-up calls per row
  bool interleaved = true;    // the rows ran interleaved call by call (round-robin over rows, shared inputs)
  bool mlock = false;         // the weights were locked in memory
  double pause_s = 0;         // idle before each timed call
  int images = 0;             // camera images encoded by every call (0: obs_latent given)
};

inline constexpr int kLatencyPlotWidth = 1200, kLatencyPlotHeight = 800;

// The first "model name" of /proc/cpuinfo, or "unknown CPU" where it has none.
std::string host_cpu_model();

// Writes a kLatencyPlotWidth x kLatencyPlotHeight PNG (atomically: an existing file is replaced whole or
// kept); throws wam::Error naming the path if it cannot, or naming the row if a row has no calls.
void write_latency_plot(const std::string& path, const std::vector<PlotRow>& rows, const PlotContext& context);

}  // namespace wam
