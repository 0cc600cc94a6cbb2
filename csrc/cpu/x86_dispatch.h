// Run-time x86 dispatch shared by the CPU kernels. The library is built for the baseline ISA;
// the hand-written AVX2/AVX-512 paths are compiled with GCC target attributes and chosen when
// the running CPU has the instructions (ESWN_X86_SIMD marks a compiler that can build them).
#pragma once

#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)
#define ESWN_X86_SIMD 1
#include <immintrin.h>

#include <cstdlib>

// An always-inlined helper compiled for AVX2 + FMA.
#define ESWN_AVX2 __attribute__((target("avx2,fma"), always_inline)) inline

namespace eswn_ops {
namespace cpu {

// AVX2 + FMA present, and not turned off by ESWN_OPS_CPU_BASELINE=1 in the environment (for
// testing the baseline paths). Read once per process.
inline bool use_avx2_fma() {
  static const bool ok = [] {
    const char* env = std::getenv("ESWN_OPS_CPU_BASELINE");
    if (env != nullptr && env[0] == '1') return false;
    __builtin_cpu_init();
    return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  }();
  return ok;
}

}  // namespace cpu
}  // namespace eswn_ops
#endif
