// The engine's compute kernels and their run-time dispatch. One table per ISA (XNNPACK-style): the portable
// table runs on any x86-64; the others are filled only when CPUID *and* the OS (XGETBV, and for AMX
// arch_prctl(ARCH_REQ_XCOMP_PERM)) allow them. Kernels are single-threaded; callers split work with the
// range fields (columns for GEMM, heads for attention, rows for the rest) across the engine's one pool.
//
// Packed weights: a Linear weight W [N, K] (PyTorch layout) is packed once, at convert time, into panels of
// kPanel = 16 output columns, zero-padded at the edges:
//   F32  : [ceil(N/16)][K][16]                      (each k row of a panel: 16 floats, one zmm / two ymm)
//   BF16 : [ceil(N/16)][ceil(K/2)][16][2]           (k pairs interleaved: the VNNI layout that AVX512_BF16's
//                                                     vdpbf16ps and an AMX B tile (16 pairs x 16 x 2) read)
// The layout is the same for every ISA, so one bundle serves every machine.
#pragma once

#include <cstddef>
#include <cstdint>
#include <optional>
#include <string_view>
#include <vector>

namespace wam::kernels {

enum class Isa : uint8_t { portable, avx2, avx512, avx512bf16, amx };
constexpr int kIsaCount = 5;
std::string_view isa_name(Isa isa);  // "portable", "avx2", "avx512", "avx512bf16", "amx"
std::optional<Isa> isa_from_name(std::string_view name);

struct CpuFeatures {
  bool avx2_fma = false;     // AVX2 + FMA + F16C, OS saves ymm state
  bool avx512 = false;       // AVX-512 F/BW/DQ/VL, OS saves zmm and opmask state
  bool avx512_bf16 = false;  // AVX512_BF16 on top of avx512
  bool amx_bf16 = false;     // AMX-TILE + AMX-BF16, and the kernel granted XTILEDATA to this process
};
CpuFeatures detect_cpu();              // cached after the first call
bool isa_supported(Isa isa);           // on this host
std::vector<Isa> supported_isas();     // portable first, in increasing order
Isa best_isa();                        // the highest supported
// The ISA to use: `forced` (from --isa or WAM_ISA) if given and supported, else the best. Throws wam::Error
// naming the ISA if it was forced but this host cannot run it.
Isa choose_isa(std::optional<Isa> forced);

constexpr int64_t kPanel = 16;
int64_t panel_count(int64_t n);                             // ceil(n / 16)
size_t packed_f32_elements(int64_t n, int64_t k);          // floats in a packed F32 weight
size_t packed_bf16_elements(int64_t n, int64_t k);         // uint16 in a packed BF16 weight
void pack_f32(const float* w, int64_t n, int64_t k, float* out);       // w is [n, k] row-major
void pack_bf16(const float* w, int64_t n, int64_t k, uint16_t* out);   // rounds to nearest even

// What the GEMM adds after C = A . W^T:
//   bias         C = AW + b
//   gelu_tanh    C = gelu_tanh(AW + b)
//   silu         C = silu(AW + b)
//   gated_residual C = R + g * (AW + b)    (R [M, N] with row stride ldc, g [N]; R may alias C)
//   residual     C = R + (AW + b)        (R as above; a conv's skip connection)
enum class Epilogue : uint8_t { none, bias, gelu_tanh, silu, gated_residual, residual };

struct GemmArgs {
  int64_t m = 0, n = 0, k = 0;
  const float* a = nullptr;     // [m, k], row stride lda
  int64_t lda = 0;
  const void* w = nullptr;      // packed (float* or uint16_t* by the kernel's dtype)
  const float* bias = nullptr;  // [n] or null (epilogues other than none may still have a null bias)
  float* c = nullptr;           // [m, n], row stride ldc
  int64_t ldc = 0;
  Epilogue epilogue = Epilogue::none;
  const float* residual = nullptr;  // gated_residual
  const float* gate = nullptr;      // gated_residual
  int64_t n_begin = 0, n_end = 0;   // the columns this call computes; n_begin a multiple of 16
  // Per-thread scratch of at least gemm_scratch_bytes(m, k, n) (the bf16 kernels buffer A there, rounded to
  // bf16). Null: the kernel uses a thread_local buffer of its own, which allocates on a thread's first use.
  void* scratch = nullptr;
  size_t scratch_bytes = 0;
};
// Enough for every ISA's GEMM: min(m, 128) rows of max(k + 32, k / 2 + 16 + n rounded up to 32) floats.
size_t gemm_scratch_bytes(int64_t m, int64_t k, int64_t n);

struct AttentionArgs {
  int64_t tq = 0, tk = 0, heads = 0, head_dim = 0;
  const float* q = nullptr;  // [tq, heads*head_dim], row stride ldq
  const float* k = nullptr;  // [tk, heads*head_dim], row stride ldk
  const float* v = nullptr;  // [tk, heads*head_dim], row stride ldv
  int64_t ldq = 0, ldk = 0, ldv = 0;
  // Keys and values in two parts along the token axis, as a joint attention over cached and new tokens has
  // them (no concatenated copy): with k_tail set, key rows [0, tk_head) are k's and v's, rows [tk_head, tk)
  // k_tail's and v_tail's (same row strides). Kernels read rows only through key_row() and value_row().
  const float* k_tail = nullptr;
  const float* v_tail = nullptr;
  int64_t tk_head = 0;
  const uint8_t* mask = nullptr;  // null, [tk] (mask_per_query false) or [tq, tk]; nonzero = attend
  bool mask_per_query = false;
  float scale = 0;                // usually 1/sqrt(head_dim)
  float* out = nullptr;           // [tq, heads*head_dim], row stride ldo
  int64_t ldo = 0;
  int64_t head_begin = 0, head_end = 0;
  float* scratch = nullptr;       // at least attention_scratch_floats(tk) floats, per calling thread
};
size_t attention_scratch_floats(int64_t tk);
const float* key_row(const AttentionArgs& args, int64_t j);    // key j's row (all heads)
const float* value_row(const AttentionArgs& args, int64_t j);  // value j's row

// Row-wise ops over [rows, c] with row stride equal to c; rows [row_begin, row_end).
struct RowArgs {
  int64_t rows = 0, c = 0, row_begin = 0, row_end = 0;
  const float* x = nullptr;
  float* y = nullptr;      // may alias x
  float eps = 0;
  const float* weight = nullptr;  // LayerNorm affine / RMSNorm weight [c], or null
  const float* bias = nullptr;    // LayerNorm affine bias [c], or null
  const float* scale = nullptr;   // LayerNorm modulate: y = LN(x) * (1 + scale) + shift, [c] or null
  const float* shift = nullptr;
};

struct RopeArgs {
  int64_t tokens = 0, heads = 0, half = 0;  // x is [tokens, heads * 2 * half]
  const float* x = nullptr;
  float* y = nullptr;                       // may alias x
  const float* cos = nullptr;               // [tokens, half]
  const float* sin = nullptr;
  int64_t row_begin = 0, row_end = 0;
};

// A 2D convolution over NHWC activations (x [h, w, ci] -> y [ho, wo, co], zero padding), as GEMMs of the
// table's kind on strips of output pixels: each strip's patches are gathered into scratch (im2col, row (pixel)
// by tap (dy, dx) by input channel, so each tap is one contiguous copy of ci floats), then multiplied by the
// weight packed as a Linear's of [co, kh * kw * ci]: the graph's Conv2d weight [co, kh, kw, ci] flattened.
// Written once over every ISA: its arithmetic is the `gemm` it is given (kernel_table(isa).f32_gemm or
// bf16_gemm), so it is as fast and as exact as that GEMM. Pixels [m_begin, m_end) of the ho * wo.
struct Conv2dArgs {
  int64_t h = 0, w = 0, ci = 0;      // x [h, w, ci], rows contiguous
  int64_t ho = 0, wo = 0, co = 0;    // y [ho, wo, co], rows contiguous
  int64_t kh = 0, kw = 0, stride = 1;
  int64_t pad_top = 0, pad_left = 0;  // bottom and right padding follow from ho, wo (reads past x are zeros)
  const float* x = nullptr;
  const void* weight = nullptr;       // packed [co, kh * kw * ci]
  const float* bias = nullptr;        // [co] or null
  const float* residual = nullptr;    // [ho, wo, co] or null: y = residual + conv (may alias y)
  float* y = nullptr;
  int64_t m_begin = 0, m_end = 0;
  void* scratch = nullptr;            // conv2d_scratch_bytes(...) per calling thread
  size_t scratch_bytes = 0;
};
constexpr int64_t kConvStrip = 128;  // output pixels per strip (the GEMMs' row block)
size_t conv2d_scratch_bytes(int64_t kh, int64_t kw, int64_t ci, int64_t co);
void conv2d(const Conv2dArgs& args, void (*gemm)(const GemmArgs&));

struct KernelTable {
  Isa isa;
  const char* f32_gemm_name;   // e.g. "f32_gemm_8x32__avx512"
  void (*f32_gemm)(const GemmArgs&);
  const char* bf16_gemm_name;  // e.g. "bf16_gemm_32x32__amx"
  void (*bf16_gemm)(const GemmArgs&);
  const char* attention_name;
  void (*attention)(const AttentionArgs&);
  void (*layer_norm)(const RowArgs&);
  void (*rms_norm)(const RowArgs&);
  void (*rope)(const RopeArgs&);
  void (*gelu_tanh)(const float* x, float* y, int64_t count);
  void (*silu)(const float* x, float* y, int64_t count);
  void (*add)(const float* a, const float* b, float* y, int64_t count);  // y = a + b; y may alias a or b
};

// The table of `isa`; throws wam::Error if this host does not support it. Entries an ISA does not improve on
// are the next lower ISA's.
const KernelTable& kernel_table(Isa isa);

}  // namespace wam::kernels
