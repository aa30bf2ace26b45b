// The watch-list rebuild of the fast ensemble stepper for athermal laws, as three XLA FFI
// custom calls on the CPU: what jaxyield/_ensemble_fast.py:rebuild does there, with the
// margins still chosen by the XLA code between the calls (so both rebuilds give the same
// list to the bit; the sums of a fold are float64 sums taken in another order):
//   write_back  the list's entries back into the element arrays (l_rel, clock, the
//               per-element threshold) and their slots cleared;
//   near_scan   one pass over every element: the fold where one is due (l_rel += the
//               streamline's strain, and each streamline's sum of l_rel), the distance to
//               threshold d = thr - |l_rel + g| (g: the streamline's strain since the fold),
//               the count of each streamline's elements with d < ceil, and those elements'
//               indices in index order (a superset of the new list: no margin exceeds ceil);
//   near_fill   the new list: the listed elements with d < their streamline's margin, in
//               index order, with their l_rel, clock and threshold, and their slots.
// The XLA rebuild spends most of its time compacting the mask of the list (a prefix sum
// over packed words and a bisection for each entry) and in the blocked scatters and
// gathers of the list; here those are a pass over the candidates, and the fold shares the pass over the elements.  Units: strains in
// units of the yield strain, float32 as in the Python code.

#include <cstdlib>
#include <cstring>

#include "queue_common.h"

namespace ffi = xla::ffi;

namespace {

using jy::inplace;

ffi::Error WriteBackImpl(ffi::AnyBuffer l_rel_in, ffi::AnyBuffer clock_in, ffi::AnyBuffer slot_in,
                         ffi::AnyBuffer thr_in, ffi::AnyBuffer wi_b, ffi::AnyBuffer wl_b, ffi::AnyBuffer wc_b,
                         ffi::AnyBuffer wthr_b, ffi::AnyBuffer wlen_b, ffi::Result<ffi::AnyBuffer> l_rel_out,
                         ffi::Result<ffi::AnyBuffer> clock_out, ffi::Result<ffi::AnyBuffer> slot_out,
                         ffi::Result<ffi::AnyBuffer> thr_out) {
  int copies = 0;
  float* l_rel = inplace<float>(l_rel_in, l_rel_out, copies);
  float* clock = inplace<float>(clock_in, clock_out, copies);
  int32_t* slot = inplace<int32_t>(slot_in, slot_out, copies);
  float* thr = inplace<float>(thr_in, thr_out, copies);
  const int32_t* wi = wi_b.typed_data<int32_t>();
  const float* wl = wl_b.typed_data<float>();
  const float* wc = wc_b.typed_data<float>();
  const float* wthr = wthr_b.typed_data<float>();
  const int64_t s = static_cast<int64_t>(l_rel_in.element_count());
  const bool per_element = thr_in.element_count() != 1;
  const int64_t wlen = std::min<int64_t>(wlen_b.typed_data<int32_t>()[0], static_cast<int64_t>(wi_b.element_count()));
  if (per_element && (thr_in.element_count() != static_cast<size_t>(s) || wthr_b.element_count() != wi_b.element_count()))
    return ffi::Error::InvalidArgument("write_back: bad sizes");
  for (int64_t j = 0; j < wlen; ++j) {
    const int64_t e = wi[j];
    if (e < 0 || e >= s) continue;  // past the elements: dropped, as the XLA scatter does
    l_rel[e] = wl[j];
    clock[e] = wc[j];
    slot[e] = -1;
    if (per_element) thr[e] = wthr[j];
  }
  return ffi::Error::Success();
}

// One streamline's elements [c, m) of l (thresholds th, or the one threshold th0): with
// FOLD, l += gf first (written back) and the new values summed into acc (float64); the
// indices (base + c) with d = th - |l + g| < ceil appended at out, their number returned.
// The vector versions do whole vectors from c on (advancing c); their sums add the lanes in
// another order than the scalar loop (float64: a rounding of the sum, not of its terms).
template <bool FOLD>
int64_t scan_row_scalar(float* l, const float* th, float th0, int64_t c, int64_t m, float gf, float g, float ceil,
                        int32_t base, int32_t* out, double& acc) {
  int64_t k = 0;
  double a0 = 0.0, a1 = 0.0;
  for (; c < m; ++c) {
    float v = l[c];
    if (FOLD) {
      v += gf;
      l[c] = v;
      ((c & 1) ? a1 : a0) += static_cast<double>(v);
    }
    const float d = (th ? th[c] : th0) - std::fabs(v + g);
    out[k] = base + static_cast<int32_t>(c);
    k += d < ceil ? 1 : 0;
  }
  acc += a0 + a1;
  return k;
}

#if defined(__x86_64__) || defined(_M_X64)
template <bool FOLD>
int64_t scan_row_sse2(float* l, const float* th, float th0, int64_t& c, int64_t m, float gf, float g, float ceil,
                      int32_t base, int32_t* out, double& acc) {
  const __m128 vgf = _mm_set1_ps(gf), vg = _mm_set1_ps(g), vc = _mm_set1_ps(ceil), vt0 = _mm_set1_ps(th0);
  const __m128 absmask = _mm_castsi128_ps(_mm_set1_epi32(0x7fffffff));
  __m128d a0 = _mm_setzero_pd(), a1 = _mm_setzero_pd();
  int64_t k = 0;
  for (; c + 4 <= m; c += 4) {
    __m128 v = _mm_loadu_ps(l + c);
    if (FOLD) {
      v = _mm_add_ps(v, vgf);
      _mm_storeu_ps(l + c, v);
      a0 = _mm_add_pd(a0, _mm_cvtps_pd(v));
      a1 = _mm_add_pd(a1, _mm_cvtps_pd(_mm_movehl_ps(v, v)));
    }
    const __m128 t = th ? _mm_loadu_ps(th + c) : vt0;
    const __m128 d = _mm_sub_ps(t, _mm_and_ps(_mm_add_ps(v, vg), absmask));
    for (int bits = _mm_movemask_ps(_mm_cmplt_ps(d, vc)); bits; bits &= bits - 1)
      out[k++] = base + static_cast<int32_t>(c + __builtin_ctz(bits));
  }
  if (FOLD) {
    alignas(16) double t2[2];
    _mm_store_pd(t2, _mm_add_pd(a0, a1));
    acc += t2[0] + t2[1];
  }
  return k;
}

// writes whole vectors at out + k: up to 7 entries past the count, all within the elements
// scanned so far (k <= c), so within a buffer of the elements' size
template <bool FOLD>
__attribute__((target("avx2,popcnt"))) int64_t scan_row_avx2(float* l, const float* th, float th0, int64_t& c,
                                                              int64_t m, float gf, float g, float ceil, int32_t base,
                                                              int32_t* out, double& acc) {
  const __m256 vgf = _mm256_set1_ps(gf), vg = _mm256_set1_ps(g), vc = _mm256_set1_ps(ceil);
  const __m256 vt0 = _mm256_set1_ps(th0), absmask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
  const __m256i iota = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  __m256d a0 = _mm256_setzero_pd(), a1 = _mm256_setzero_pd();
  int64_t k = 0;
  for (; c + 8 <= m; c += 8) {
    __m256 v = _mm256_loadu_ps(l + c);
    if (FOLD) {
      v = _mm256_add_ps(v, vgf);
      _mm256_storeu_ps(l + c, v);
      a0 = _mm256_add_pd(a0, _mm256_cvtps_pd(_mm256_castps256_ps128(v)));
      a1 = _mm256_add_pd(a1, _mm256_cvtps_pd(_mm256_extractf128_ps(v, 1)));
    }
    const __m256 t = th ? _mm256_loadu_ps(th + c) : vt0;
    const __m256 d = _mm256_sub_ps(t, _mm256_and_ps(_mm256_add_ps(v, vg), absmask));
    const int bits = _mm256_movemask_ps(_mm256_cmp_ps(d, vc, _CMP_LT_OQ));
    const __m256i idx = _mm256_add_epi32(_mm256_set1_epi32(base + static_cast<int32_t>(c)), iota);
    const __m256i sel = _mm256_load_si256(reinterpret_cast<const __m256i*>(jy::pack_table.lanes[bits]));
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(out + k), _mm256_permutevar8x32_epi32(idx, sel));
    k += __builtin_popcount(static_cast<unsigned>(bits));
  }
  if (FOLD) {
    alignas(32) double t4[4];
    _mm256_store_pd(t4, _mm256_add_pd(a0, a1));
    acc += (t4[0] + t4[1]) + (t4[2] + t4[3]);
  }
  return k;
}
#endif

template <bool FOLD>
int64_t scan_row(float* l, const float* th, float th0, int64_t m, float gf, float g, float ceil, int32_t base,
                 int32_t* out, double& acc, int simd) {
  int64_t c = 0, k = 0;
#if defined(__x86_64__) || defined(_M_X64)
  if (simd == 2) k = scan_row_avx2<FOLD>(l, th, th0, c, m, gf, g, ceil, base, out, acc);
  else if (simd == 1) k = scan_row_sse2<FOLD>(l, th, th0, c, m, gf, g, ceil, base, out, acc);
#endif
  return k + scan_row_scalar<FOLD>(l, th, th0, c, m, gf, g, ceil, base, out + k, acc);
}

ffi::Error NearScanImpl(ffi::AnyBuffer l_rel_in, ffi::AnyBuffer thr_b, ffi::AnyBuffer gf_b, ffi::AnyBuffer g_b,
                        ffi::AnyBuffer par_b, ffi::Result<ffi::AnyBuffer> l_rel_out,
                        ffi::Result<ffi::AnyBuffer> lsum_out, ffi::Result<ffi::AnyBuffer> counts_out,
                        ffi::Result<ffi::AnyBuffer> cand_out, ffi::Result<ffi::AnyBuffer> ncand_out) {
  int copies = 0;
  float* l_rel = inplace<float>(l_rel_in, l_rel_out, copies);
  const float* thr = thr_b.typed_data<float>();
  const float* gf = gf_b.typed_data<float>();
  const float* g = g_b.typed_data<float>();
  const float ceil = par_b.typed_data<float>()[0];
  const bool fold = par_b.typed_data<float>()[1] != 0.0f;
  double* lsum = lsum_out->typed_data<double>();
  int32_t* counts = counts_out->typed_data<int32_t>();
  int32_t* cand = cand_out->typed_data<int32_t>();
  const int64_t s = static_cast<int64_t>(l_rel_in.element_count());
  const int64_t n = static_cast<int64_t>(g_b.element_count());
  const bool per_element = thr_b.element_count() != 1;
  if (n < 1 || s % n != 0 || (per_element && thr_b.element_count() != static_cast<size_t>(s)) ||
      cand_out->element_count() != static_cast<size_t>(s) || s >= (int64_t{1} << 31))
    return ffi::Error::InvalidArgument("near_scan: bad sizes");
  const int64_t m = s / n;
  const int simd = jy::simd_level();
  int64_t nc = 0;
  for (int64_t r = 0; r < n; ++r) {
    float* l = l_rel + r * m;
    const float* th = per_element ? thr + r * m : nullptr;
    const int32_t base = static_cast<int32_t>(r * m);
    double acc = 0.0;
    const int64_t k = fold ? scan_row<true>(l, th, thr[0], m, gf[r], g[r], ceil, base, cand + nc, acc, simd)
                           : scan_row<false>(l, th, thr[0], m, gf[r], g[r], ceil, base, cand + nc, acc, simd);
    lsum[r] = acc;
    counts[r] = static_cast<int32_t>(k);
    nc += k;
  }
  ncand_out->typed_data<int32_t>()[0] = static_cast<int32_t>(nc);
  return ffi::Error::Success();
}

ffi::Error NearFillImpl(ffi::AnyBuffer slot_in, ffi::AnyBuffer wi_in, ffi::AnyBuffer wl_in, ffi::AnyBuffer wc_in,
                        ffi::AnyBuffer wthr_in, ffi::AnyBuffer l_rel_b, ffi::AnyBuffer clock_b, ffi::AnyBuffer thr_b,
                        ffi::AnyBuffer cand_b, ffi::AnyBuffer ncand_b, ffi::AnyBuffer g_b, ffi::AnyBuffer margin_b,
                        ffi::Result<ffi::AnyBuffer> slot_out, ffi::Result<ffi::AnyBuffer> wi_out,
                        ffi::Result<ffi::AnyBuffer> wl_out, ffi::Result<ffi::AnyBuffer> wc_out,
                        ffi::Result<ffi::AnyBuffer> wthr_out, ffi::Result<ffi::AnyBuffer> wlen_out) {
  int copies = 0;
  int32_t* slot = inplace<int32_t>(slot_in, slot_out, copies);
  int32_t* wi = inplace<int32_t>(wi_in, wi_out, copies);
  float* wl = inplace<float>(wl_in, wl_out, copies);
  float* wc = inplace<float>(wc_in, wc_out, copies);
  float* wthr = inplace<float>(wthr_in, wthr_out, copies);
  const float* l_rel = l_rel_b.typed_data<float>();
  const float* clock = clock_b.typed_data<float>();
  const float* thr = thr_b.typed_data<float>();
  const int32_t* cand = cand_b.typed_data<int32_t>();
  const float* g = g_b.typed_data<float>();
  const float* margin = margin_b.typed_data<float>();
  const int64_t s = static_cast<int64_t>(l_rel_b.element_count());
  const int64_t n = static_cast<int64_t>(g_b.element_count());
  const int64_t cap = static_cast<int64_t>(wi_in.element_count());
  const bool per_element = thr_b.element_count() != 1;
  if (n < 1 || s % n != 0 || (per_element && wthr_in.element_count() != static_cast<size_t>(cap)))
    return ffi::Error::InvalidArgument("near_fill: bad sizes");
  const int64_t m = s / n;
  const int64_t nc = std::min<int64_t>(ncand_b.typed_data<int32_t>()[0], static_cast<int64_t>(cand_b.element_count()));
  int64_t k = 0;
  int64_t r = 0, row_end = m;
  for (int64_t c = 0; c < nc && k < cap; ++c) {
    const int64_t e = cand[c];
    while (e >= row_end) { ++r; row_end += m; }  // the candidates are in index order
    const float th = per_element ? thr[e] : thr[0];
    const float d = th - std::fabs(l_rel[e] + g[r]);
    if (!(d < margin[r])) continue;
    wi[k] = static_cast<int32_t>(e);
    wl[k] = l_rel[e];
    wc[k] = clock[e];
    if (per_element) wthr[k] = th;
    slot[e] = static_cast<int32_t>(k);
    ++k;
  }
  wlen_out->typed_data<int32_t>()[0] = static_cast<int32_t>(k);
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JyWriteBack, WriteBackImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // l_rel
                                  .Arg<ffi::AnyBuffer>()  // clock
                                  .Arg<ffi::AnyBuffer>()  // slot
                                  .Arg<ffi::AnyBuffer>()  // thr (per element, or the one threshold)
                                  .Arg<ffi::AnyBuffer>()  // wi
                                  .Arg<ffi::AnyBuffer>()  // wl
                                  .Arg<ffi::AnyBuffer>()  // wc
                                  .Arg<ffi::AnyBuffer>()  // wthr
                                  .Arg<ffi::AnyBuffer>()  // wlen (1,)
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>());

XLA_FFI_DEFINE_HANDLER_SYMBOL(JyNearScan, NearScanImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // l_rel
                                  .Arg<ffi::AnyBuffer>()  // thr
                                  .Arg<ffi::AnyBuffer>()  // gf (n,) float32: the fold
                                  .Arg<ffi::AnyBuffer>()  // g (n,) float32
                                  .Arg<ffi::AnyBuffer>()  // (ceil, fold or not) float32
                                  .Ret<ffi::AnyBuffer>()  // l_rel
                                  .Ret<ffi::AnyBuffer>()  // lsum (n,) float64 (with the fold)
                                  .Ret<ffi::AnyBuffer>()  // counts (n,) int32
                                  .Ret<ffi::AnyBuffer>()  // candidates (s,) int32
                                  .Ret<ffi::AnyBuffer>());  // their number (1,) int32

XLA_FFI_DEFINE_HANDLER_SYMBOL(JyNearFill, NearFillImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // slot
                                  .Arg<ffi::AnyBuffer>()  // wi
                                  .Arg<ffi::AnyBuffer>()  // wl
                                  .Arg<ffi::AnyBuffer>()  // wc
                                  .Arg<ffi::AnyBuffer>()  // wthr
                                  .Arg<ffi::AnyBuffer>()  // l_rel
                                  .Arg<ffi::AnyBuffer>()  // clock
                                  .Arg<ffi::AnyBuffer>()  // thr
                                  .Arg<ffi::AnyBuffer>()  // candidates
                                  .Arg<ffi::AnyBuffer>()  // their number (1,)
                                  .Arg<ffi::AnyBuffer>()  // g (n,) float32
                                  .Arg<ffi::AnyBuffer>()  // margin (n,) float32
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>());  // wlen (1,)
