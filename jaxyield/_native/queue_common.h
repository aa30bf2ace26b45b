// Pieces shared by the native yield queues (thermal_queue.cc, athermal_queue.cc): the
// queued-clock sentinel, the random stream, the time a linear path spends above a
// threshold, and the in-place output buffers of aliased arguments.

#pragma once

#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>

#include <algorithm>

#if defined(__SSE2__)
#include <immintrin.h>
#endif

#include "xla/ffi/api/ffi.h"

namespace jy {

namespace ffi = xla::ffi;

constexpr float BIG = 3.0e38f;  // clock of an element queued to yield in this step

// v clamped to [0, 1] as minss/maxss: GCC turns std::min(std::max(v, 0), 1) of a quotient
// into two branches, which the phase-1 pass takes at random (most of its time, measured)
inline float clamp01(float v) {
#if defined(__SSE2__)
  return _mm_cvtss_f32(_mm_min_ss(_mm_max_ss(_mm_set_ss(v), _mm_setzero_ps()), _mm_set_ss(1.0f)));
#else
  return std::min(std::max(v, 0.0f), 1.0f);
#endif
}

// time a linear path from x0 to x1 (taking dur) spends at |x| > lc
inline float above_time(float x0, float x1, float dur, float lc) {
  float ad = std::max(std::fabs(x1 - x0), 1e-30f);
  float up = clamp01((std::max(x0, x1) - lc) / ad);
  float lo = clamp01((-lc - std::min(x0, x1)) / ad);
  return dur * (up + lo);
}

// splitmix64 seeded xoshiro256** (a stream per call from the step's key words)
struct Rng {
  uint64_t s[4];
  static uint64_t splitmix(uint64_t& z) {
    uint64_t r = (z += 0x9E3779B97F4A7C15ULL);
    r = (r ^ (r >> 30)) * 0xBF58476D1CE4E5B9ULL;
    r = (r ^ (r >> 27)) * 0x94D049BB133111EBULL;
    return r ^ (r >> 31);
  }
  explicit Rng(uint64_t seed) {
    for (auto& v : s) v = splitmix(seed);
  }
  static uint64_t rotl(uint64_t v, int r) { return (v << r) | (v >> (64 - r)); }
  uint64_t next() {
    uint64_t out = rotl(s[1] * 5, 7) * 9, t = s[1] << 17;
    s[2] ^= s[0]; s[3] ^= s[1]; s[1] ^= s[2]; s[0] ^= s[3]; s[2] ^= t; s[3] = rotl(s[3], 45);
    return out;
  }
  float exponential() {  // Exp(1) from a uniform on (0, 1) (32 bits), in float: the clocks are float32
    const float u = static_cast<float>((static_cast<double>(next() >> 32) + 0.5) * 0x1.0p-32);
    return 0.0f - std::log(u);  // +0 where u rounds to 1
  }
  int32_t below(int32_t m) {  // uniform on [0, m)
    return static_cast<int32_t>(((next() >> 32) * static_cast<uint64_t>(m)) >> 32);
  }
};

// lane indices of the set bits of each 8-bit mask, in order (the rest 0): a vector's
// selected lanes packed to its front by one permute, so the AVX2 passes have no branch on
// the mask (taken at random, that branch was a third of the rebuild's pass, measured)
struct PackTable {
  alignas(32) int32_t lanes[256][8];
  PackTable() {
    for (int b = 0; b < 256; ++b) {
      int k = 0;
      for (int i = 0; i < 8; ++i) lanes[b][i] = 0;
      for (int i = 0; i < 8; ++i)
        if (b & (1 << i)) lanes[b][k++] = i;
    }
  }
};
inline const PackTable pack_table;

// a prefetch GCC keeps: it deletes __builtin_prefetch where nothing else in the block is
// needed (the athermal queue's lookahead compiled to nothing, seen in its assembly)
inline void prefetch(const void* p) {
#if defined(__x86_64__) || defined(_M_X64)
  asm volatile("prefetcht0 %0" : : "m"(*static_cast<const char*>(p)));
#else
  __builtin_prefetch(p);
#endif
}

// the widest vector pass this CPU runs (0 scalar, 1 SSE2, 2 AVX2), unless
// JAXYIELD_NATIVE_SIMD (scalar, sse2) names a narrower one (the tests compare them)
inline int simd_level() {
#if defined(__x86_64__) || defined(_M_X64)
  const char* want = std::getenv("JAXYIELD_NATIVE_SIMD");
  if (want != nullptr && std::strcmp(want, "scalar") == 0) return 0;
  if (want != nullptr && std::strcmp(want, "sse2") == 0) return 1;
  return __builtin_cpu_supports("avx2") ? 2 : 1;
#else
  return 0;
#endif
}

// the output buffer of an aliased argument: XLA normally hands over the same memory; where
// it did not (the input still live elsewhere), the input is copied first
template <typename T>
T* inplace(ffi::AnyBuffer in, ffi::Result<ffi::AnyBuffer> out, int& copies) {
  T* dst = out->typed_data<T>();
  const T* src = in.typed_data<T>();
  if (dst != src) {
    std::memcpy(dst, src, in.size_bytes());
    ++copies;
  }
  return dst;
}

}  // namespace jy
