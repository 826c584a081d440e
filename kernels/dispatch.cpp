// Feature detection and the one init-once table per ISA: portable first, then each ISA overrides the entries
// it improves on (the fill_* functions of kernels/<isa>/).
#include <cpuid.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <array>
#include <cstdlib>
#include <mutex>

#include "base/error.h"
#include "kernels/isa_tables.h"
#include "kernels/kernels.h"

namespace wam::kernels {
namespace {

constexpr std::array<std::string_view, kIsaCount> kNames = {"portable", "avx2", "avx512", "avx512bf16", "amx"};

uint64_t xgetbv0() {
  uint32_t eax, edx;
  __asm__ volatile("xgetbv" : "=a"(eax), "=d"(edx) : "c"(0));
  return (uint64_t(edx) << 32) | eax;
}

// AMX tile data is off by default for a process: Linux grants it on request (ARCH_REQ_XCOMP_PERM).
bool request_amx_permission() {
  constexpr int kArchReqXcompPerm = 0x1023;
  constexpr int kXfeatureXtiledata = 18;
  return syscall(SYS_arch_prctl, kArchReqXcompPerm, kXfeatureXtiledata) == 0;
}

CpuFeatures detect() {
  CpuFeatures f;
  unsigned a, b, c, d;
  if (!__get_cpuid(1, &a, &b, &c, &d)) return f;
  const bool osxsave = c & (1u << 27), fma = c & (1u << 12), f16c = c & (1u << 29), avx = c & (1u << 28);
  if (!osxsave || !avx) return f;
  const uint64_t xcr0 = xgetbv0();
  const bool ymm_state = (xcr0 & 0x6) == 0x6;             // SSE + AVX state
  const bool zmm_state = (xcr0 & 0xe6) == 0xe6;           // + opmask, ZMM_Hi256, Hi16_ZMM
  const bool tile_state = (xcr0 & (3ull << 17)) == (3ull << 17);  // XTILECFG + XTILEDATA
  if (__get_cpuid_max(0, nullptr) < 7) return f;
  __cpuid_count(7, 0, a, b, c, d);
  const bool avx2 = b & (1u << 5);
  const bool avx512f = b & (1u << 16), avx512dq = b & (1u << 17), avx512bw = b & (1u << 30), avx512vl = b & (1u << 31);
  const bool amx_bf16 = d & (1u << 22), amx_tile = d & (1u << 24);
  unsigned a1 = 0, b1 = 0, c1 = 0, d1 = 0;
  __cpuid_count(7, 1, a1, b1, c1, d1);
  const bool avx512_bf16 = a1 & (1u << 5);
  f.avx2_fma = ymm_state && avx2 && fma && f16c;
  f.avx512 = f.avx2_fma && zmm_state && avx512f && avx512dq && avx512bw && avx512vl;
  f.avx512_bf16 = f.avx512 && avx512_bf16;
  f.amx_bf16 = f.avx512_bf16 && tile_state && amx_tile && amx_bf16 && request_amx_permission();
  return f;
}

}  // namespace

std::string_view isa_name(Isa isa) { return kNames[static_cast<size_t>(isa)]; }

std::optional<Isa> isa_from_name(std::string_view name) {
  for (size_t i = 0; i < kNames.size(); ++i)
    if (kNames[i] == name) return static_cast<Isa>(i);
  return std::nullopt;
}

CpuFeatures detect_cpu() {
  static const CpuFeatures features = detect();
  return features;
}

bool isa_supported(Isa isa) {
  const CpuFeatures f = detect_cpu();
  switch (isa) {
    case Isa::portable: return true;
    case Isa::avx2: return f.avx2_fma;
    case Isa::avx512: return f.avx512;
    case Isa::avx512bf16: return f.avx512_bf16;
    case Isa::amx: return f.amx_bf16;
  }
  return false;
}

std::vector<Isa> supported_isas() {
  std::vector<Isa> out;
  for (int i = 0; i < kIsaCount; ++i)
    if (isa_supported(static_cast<Isa>(i))) out.push_back(static_cast<Isa>(i));
  return out;
}

Isa best_isa() { return supported_isas().back(); }

Isa choose_isa(std::optional<Isa> forced) {
  if (!forced) {
    if (const char* env = std::getenv("WAM_ISA"); env && *env) {
      forced = isa_from_name(env);
      if (!forced) fail("WAM_ISA: unknown ISA '", env, "' (expected portable, avx2, avx512, avx512bf16 or amx)");
    }
  }
  if (!forced) return best_isa();
  if (!isa_supported(*forced)) fail("ISA '", isa_name(*forced), "' is not supported on this machine (best: ", isa_name(best_isa()), ")");
  return *forced;
}

const KernelTable& kernel_table(Isa isa) {
  static std::array<KernelTable, kIsaCount> tables;
  static std::once_flag once;
  std::call_once(once, [] {
    // Each table starts as a copy of the one below it, so an ISA only overrides what it improves.
    tables[0] = portable_table();
    for (int i = 1; i < kIsaCount; ++i) {
      tables[i] = tables[i - 1];
      tables[i].isa = static_cast<Isa>(i);
      if (!isa_supported(static_cast<Isa>(i))) continue;
      switch (static_cast<Isa>(i)) {
        case Isa::avx2: fill_avx2(tables[i]); break;
        case Isa::avx512: fill_avx512(tables[i]); break;
        case Isa::avx512bf16: fill_avx512bf16(tables[i]); break;
        case Isa::amx: fill_amx(tables[i]); break;
        case Isa::portable: break;
      }
    }
  });
  if (!isa_supported(isa)) fail("ISA '", isa_name(isa), "' is not supported on this machine");
  return tables[static_cast<size_t>(isa)];
}

}  // namespace wam::kernels
