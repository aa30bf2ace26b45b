// The athermal yield queue of the fast ensemble stepper (one step's phases 1 and 2), as an
// XLA FFI custom call on the CPU: what jaxyield/_fast_step.py:step does for an athermal
// law (the EPM, SGR at x = 0), with the queue taken one yield at a time in queue order.
// Phase 1 spends every watch-list member's clock along its unkicked path over the step and
// queues those whose clock runs out (in list order); phase 2 takes the queue.
// An element above its threshold yields when its clock (Exp(1) of above-threshold time,
// units tau0) runs out; a yield releases its strain, is reborn at l = 0 with a fresh clock
// (and, with per-element thresholds, a fresh threshold sqrt(2 xg Exp(1) / k)) and kicks one
// random element on each of its streamline and the two neighbouring ones by w l (-1, 2, -1).
// A kicked watch-list member's clock is re-accounted along its new path over the rest of
// the step and, if it runs out there, the member is queued (a cascade); a kicked outsider
// that lands within its streamline's margin of threshold joins the watch list.
//
// Phase 1 is here too: for the EPM the list is a few thousand entries, and the XLA pass
// over it costs more in per-operation overhead than in arithmetic.
// The XLA loop takes its queue 256 yields at a time (a chunk's yields do not see each
// other's kicks); here each yield sees every earlier one: the chunk-of-one limit of the
// same rule.  Units: time in tau0 units, strains in units of the yield strain, float32
// per element as in the Python code.

#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <utility>
#include <vector>

#include "queue_common.h"

namespace ffi = xla::ffi;

namespace {

using jy::above_time;
using jy::BIG;
using jy::inplace;
using jy::Rng;

// first time the linear path x0 -> x1 (taking dur) is at |x| > lc (dur if never)
float entry_time(float x0, float x1, float dur, float lc) {
  if (std::fabs(x0) > lc) return 0.0f;
  const float d = x1 - x0;
  float f = 1.0f;
  if (d > 0.0f) f = (lc - x0) / d;
  else if (d < 0.0f) f = (x0 + lc) / (-d);
  return dur * std::min(std::max(f, 0.0f), 1.0f);
}

// Phase 1's pass: every list entry [j0, j1) along its unkicked path over the step (x from
// x0 = x1 - gd h to x1 = wl + ge on its streamline); its clock spends the time above
// threshold (an entry below it all step spends nothing); an entry whose clock runs out gets
// BIG and is listed, with its clock before the step, in list order.  No branch per entry
// (taken at random, they cost more than the arithmetic); the SIMD versions compute the same
// IEEE operations lane by lane, so all three agree to the bit.
struct Pass1 {
  const int32_t* wi;
  const float* wl;
  float* wc;
  const float* wthr;  // per entry, or the one threshold
  bool per_element;
  const float* ge;
  const float* gd;
  float h, h_tau0;
  int64_t s, m;
  int32_t* ran_out;
  float* ran_out_ck;
};

// streamline of element e (0 <= e < s) without an integer division
inline int64_t row_of(int64_t e, int64_t m, double inv_m) {
  int64_t r = static_cast<int64_t>(static_cast<double>(e) * inv_m);
  if (r * m > e) --r;
  else if ((r + 1) * m <= e) ++r;
  return r;
}

int64_t pass1_scalar(const Pass1& q, int64_t j0, int64_t j1, int64_t ny) {
  const double inv_m = 1.0 / static_cast<double>(q.m);
  for (int64_t j = j0; j < j1; ++j) {
    const int64_t row = row_of(std::min<int64_t>(q.wi[j], q.s - 1), q.m, inv_m);
    const float x1 = q.wl[j] + q.ge[row];
    const float x0 = x1 - q.gd[row] * q.h;
    const float lc = q.per_element ? q.wthr[j] : q.wthr[0];
    const float ck = q.wc[j];
    const float inv_ad = 1.0f / std::max(std::fabs(x1 - x0), 1e-30f);
    const float frac = jy::clamp01((std::max(x0, x1) - lc) * inv_ad) + jy::clamp01((-lc - std::min(x0, x1)) * inv_ad);
    const float left = ck - frac * q.h_tau0;
    const bool out = left <= 0.0f;
    q.wc[j] = out ? BIG : left;
    q.ran_out[ny] = static_cast<int32_t>(j);
    q.ran_out_ck[ny] = ck;
    ny += out ? 1 : 0;
  }
  return ny;
}

#if defined(__x86_64__) || defined(_M_X64)
// streamlines in float: exact while s + m <= 2^24 (the caller checks); the scalar max/min
// pick the same operand as maxps/minps for the finite values here
int64_t pass1_sse2(const Pass1& q, int64_t& j, int64_t j1, int64_t ny) {
  const __m128 vinv_m = _mm_set1_ps(1.0f / static_cast<float>(q.m)), vm = _mm_set1_ps(static_cast<float>(q.m));
  const __m128 vsmax = _mm_set1_ps(static_cast<float>(q.s - 1)), one = _mm_set1_ps(1.0f), zero = _mm_setzero_ps();
  const __m128 tiny = _mm_set1_ps(1e-30f), vh = _mm_set1_ps(q.h), vht = _mm_set1_ps(q.h_tau0), vbig = _mm_set1_ps(BIG);
  const __m128 absmask = _mm_castsi128_ps(_mm_set1_epi32(0x7fffffff)), lc0 = _mm_set1_ps(q.wthr[0]);
  alignas(16) int32_t rr[4];
  alignas(16) float c4[4];
  for (; j + 4 <= j1; j += 4) {
    const __m128 ef = _mm_min_ps(_mm_cvtepi32_ps(_mm_loadu_si128(reinterpret_cast<const __m128i*>(q.wi + j))), vsmax);
    __m128 rf = _mm_cvtepi32_ps(_mm_cvttps_epi32(_mm_mul_ps(ef, vinv_m)));
    rf = _mm_sub_ps(rf, _mm_and_ps(_mm_cmpgt_ps(_mm_mul_ps(rf, vm), ef), one));
    rf = _mm_add_ps(rf, _mm_and_ps(_mm_cmple_ps(_mm_mul_ps(_mm_add_ps(rf, one), vm), ef), one));
    _mm_store_si128(reinterpret_cast<__m128i*>(rr), _mm_cvttps_epi32(rf));
    const __m128 g_e = _mm_setr_ps(q.ge[rr[0]], q.ge[rr[1]], q.ge[rr[2]], q.ge[rr[3]]);
    const __m128 g_d = _mm_setr_ps(q.gd[rr[0]], q.gd[rr[1]], q.gd[rr[2]], q.gd[rr[3]]);
    const __m128 x1 = _mm_add_ps(_mm_loadu_ps(q.wl + j), g_e);
    const __m128 x0 = _mm_sub_ps(x1, _mm_mul_ps(g_d, vh));
    const __m128 lc = q.per_element ? _mm_loadu_ps(q.wthr + j) : lc0;
    const __m128 ck = _mm_loadu_ps(q.wc + j);
    const __m128 inv_ad = _mm_div_ps(one, _mm_max_ps(_mm_and_ps(_mm_sub_ps(x1, x0), absmask), tiny));
    const __m128 up = _mm_min_ps(_mm_max_ps(_mm_mul_ps(_mm_sub_ps(_mm_max_ps(x0, x1), lc), inv_ad), zero), one);
    const __m128 lo = _mm_min_ps(_mm_max_ps(_mm_mul_ps(_mm_sub_ps(_mm_sub_ps(zero, lc), _mm_min_ps(x0, x1)), inv_ad), zero), one);
    const __m128 left = _mm_sub_ps(ck, _mm_mul_ps(_mm_add_ps(up, lo), vht));
    const __m128 out = _mm_cmple_ps(left, zero);
    _mm_storeu_ps(q.wc + j, _mm_or_ps(_mm_and_ps(out, vbig), _mm_andnot_ps(out, left)));
    int bits = _mm_movemask_ps(out);
    if (bits) {
      _mm_store_ps(c4, ck);
      for (; bits; bits &= bits - 1) {
        const int b = __builtin_ctz(bits);
        q.ran_out[ny] = static_cast<int32_t>(j + b);
        q.ran_out_ck[ny++] = c4[b];
      }
    }
  }
  return ny;
}

// writes whole vectors into the lists (up to 7 entries past their count: they hold wlen + 8)
__attribute__((target("avx2,popcnt"))) int64_t pass1_avx2(const Pass1& q, int64_t& j, int64_t j1, int64_t ny) {
  const __m256 vinv_m = _mm256_set1_ps(1.0f / static_cast<float>(q.m)), vm = _mm256_set1_ps(static_cast<float>(q.m));
  const __m256 vsmax = _mm256_set1_ps(static_cast<float>(q.s - 1)), one = _mm256_set1_ps(1.0f), zero = _mm256_setzero_ps();
  const __m256 tiny = _mm256_set1_ps(1e-30f), vh = _mm256_set1_ps(q.h), vht = _mm256_set1_ps(q.h_tau0);
  const __m256 vbig = _mm256_set1_ps(BIG), lc0 = _mm256_set1_ps(q.wthr[0]);
  const __m256 absmask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
  const __m256i iota = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  int32_t* ran_out = q.ran_out;
  float* ran_out_ck = q.ran_out_ck;
  for (; j + 8 <= j1; j += 8) {
    const __m256 ef = _mm256_min_ps(_mm256_cvtepi32_ps(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(q.wi + j))), vsmax);
    __m256 rf = _mm256_round_ps(_mm256_mul_ps(ef, vinv_m), _MM_FROUND_TO_ZERO | _MM_FROUND_NO_EXC);
    rf = _mm256_sub_ps(rf, _mm256_and_ps(_mm256_cmp_ps(_mm256_mul_ps(rf, vm), ef, _CMP_GT_OQ), one));
    rf = _mm256_add_ps(rf, _mm256_and_ps(_mm256_cmp_ps(_mm256_mul_ps(_mm256_add_ps(rf, one), vm), ef, _CMP_LE_OQ), one));
    const __m256i ri = _mm256_cvttps_epi32(rf);
    // the list is mostly in element order (rebuilds write it so): eight entries on one
    // streamline take its strain and rate by broadcast instead of two gathers
    __m256 g_e, g_d;
    const int r0 = _mm256_cvtsi256_si32(ri);
    if (_mm256_movemask_ps(_mm256_castsi256_ps(_mm256_cmpeq_epi32(ri, _mm256_set1_epi32(r0)))) == 0xFF) {
      g_e = _mm256_set1_ps(q.ge[r0]);
      g_d = _mm256_set1_ps(q.gd[r0]);
    } else {
      g_e = _mm256_i32gather_ps(q.ge, ri, 4);
      g_d = _mm256_i32gather_ps(q.gd, ri, 4);
    }
    const __m256 x1 = _mm256_add_ps(_mm256_loadu_ps(q.wl + j), g_e);
    const __m256 x0 = _mm256_sub_ps(x1, _mm256_mul_ps(g_d, vh));
    const __m256 lc = q.per_element ? _mm256_loadu_ps(q.wthr + j) : lc0;
    const __m256 ck = _mm256_loadu_ps(q.wc + j);
    const __m256 inv_ad = _mm256_div_ps(one, _mm256_max_ps(_mm256_and_ps(_mm256_sub_ps(x1, x0), absmask), tiny));
    const __m256 up = _mm256_min_ps(_mm256_max_ps(_mm256_mul_ps(_mm256_sub_ps(_mm256_max_ps(x0, x1), lc), inv_ad), zero), one);
    const __m256 lo = _mm256_min_ps(
        _mm256_max_ps(_mm256_mul_ps(_mm256_sub_ps(_mm256_sub_ps(zero, lc), _mm256_min_ps(x0, x1)), inv_ad), zero), one);
    const __m256 left = _mm256_sub_ps(ck, _mm256_mul_ps(_mm256_add_ps(up, lo), vht));
    const __m256 out = _mm256_cmp_ps(left, zero, _CMP_LE_OQ);
    _mm256_storeu_ps(q.wc + j, _mm256_blendv_ps(left, vbig, out));
    const int bits = _mm256_movemask_ps(out);
    const __m256i sel = _mm256_load_si256(reinterpret_cast<const __m256i*>(jy::pack_table.lanes[bits]));
    const __m256i idx = _mm256_add_epi32(_mm256_set1_epi32(static_cast<int32_t>(j)), iota);
    _mm256_storeu_si256(reinterpret_cast<__m256i*>(ran_out + ny), _mm256_permutevar8x32_epi32(idx, sel));
    _mm256_storeu_ps(ran_out_ck + ny, _mm256_permutevar8x32_ps(ck, sel));
    ny += __builtin_popcount(static_cast<unsigned>(bits));
  }
  return ny;
}
#endif

// the widest pass jy::simd_level allows (the vector ones need rows exact in float)
int64_t pass1(const Pass1& q, int64_t wlen) {
  int64_t j = 0, ny = 0;
#if defined(__x86_64__) || defined(_M_X64)
  if (q.s + q.m <= (int64_t{1} << 24)) {
    const int simd = jy::simd_level();
    if (simd == 2) ny = pass1_avx2(q, j, wlen, ny);
    else if (simd == 1) ny = pass1_sse2(q, j, wlen, ny);
  }
#endif
  return pass1_scalar(q, j, wlen, ny);
}

ffi::Error AthermalQueueImpl(ffi::AnyBuffer l_rel_in, ffi::AnyBuffer slot_in, ffi::AnyBuffer wi_in,
                             ffi::AnyBuffer wl_in, ffi::AnyBuffer wc_in, ffi::AnyBuffer wthr_in,
                             ffi::AnyBuffer wlen_in, ffi::AnyBuffer clock_b, ffi::AnyBuffer thr_b,
                             ffi::AnyBuffer rowpar_b, ffi::AnyBuffer par_b, ffi::AnyBuffer seed_b,
                             ffi::Result<ffi::AnyBuffer> l_rel_out, ffi::Result<ffi::AnyBuffer> slot_out,
                             ffi::Result<ffi::AnyBuffer> wi_out, ffi::Result<ffi::AnyBuffer> wl_out,
                             ffi::Result<ffi::AnyBuffer> wc_out, ffi::Result<ffi::AnyBuffer> wthr_out,
                             ffi::Result<ffi::AnyBuffer> wlen_out, ffi::Result<ffi::AnyBuffer> jumps_out,
                             ffi::Result<ffi::AnyBuffer> stats_out) {
  const auto t_start = std::chrono::steady_clock::now();
  int copies = 0;
  float* l_rel = inplace<float>(l_rel_in, l_rel_out, copies);
  int32_t* slot = inplace<int32_t>(slot_in, slot_out, copies);
  int32_t* wi = inplace<int32_t>(wi_in, wi_out, copies);
  float* wl = inplace<float>(wl_in, wl_out, copies);
  float* wc = inplace<float>(wc_in, wc_out, copies);
  float* wthr = inplace<float>(wthr_in, wthr_out, copies);
  int32_t* wlen_p = inplace<int32_t>(wlen_in, wlen_out, copies);
  const float* clock = clock_b.typed_data<float>();
  const float* thr = thr_b.typed_data<float>();
  const float* rowpar = rowpar_b.typed_data<float>();
  const float* par = par_b.typed_data<float>();
  const uint32_t* seed = seed_b.typed_data<uint32_t>();
  double* jumps = jumps_out->typed_data<double>();
  int32_t* stats = stats_out->typed_data<int32_t>();

  const int64_t s = static_cast<int64_t>(l_rel_in.element_count());
  const int64_t cap = static_cast<int64_t>(wi_in.element_count());
  const int64_t n = static_cast<int64_t>(rowpar_b.element_count()) / 4;
  // per-element thresholds: thr has one per element and wthr one per list entry; else
  // both are the one uniform threshold
  const bool per_element = thr_b.element_count() != 1;
  const bool thr_ok = per_element ? (thr_b.element_count() == static_cast<size_t>(s) &&
                                     wthr_in.element_count() == static_cast<size_t>(cap))
                                  : wthr_in.element_count() == 1;
  if (n < 1 || s % n != 0 || !thr_ok) return ffi::Error::InvalidArgument("athermal_queue: bad sizes");
  const int64_t m = s / n;
  const float* ge = rowpar;
  const float* gd = rowpar + n;
  const float* gref = rowpar + 2 * n;
  const float* margin = rowpar + 3 * n;
  const float h = par[0], tau0 = par[1], w = par[2], decay_rate = par[3], k = par[4], xg = par[5];
  const float kw[3] = {-1.0f, 2.0f, -1.0f};
  const float h_tau0 = h / tau0;
  Rng rng((static_cast<uint64_t>(seed[0]) << 32) | seed[1]);
  auto thr_at = [&](int64_t e) { return per_element ? thr[e] : thr[0]; };
  auto lc_at = [&](int64_t tp) { return per_element ? wthr[tp] : wthr[0]; };

  std::fill(jumps, jumps + 2 * n, 0.0);
  int64_t wlen = wlen_p[0];
  bool over = false;
  int64_t events = 0;
  const int64_t max_events = 8 * s + 1024;  // an endless avalanche is an error

  const double inv_m = 1.0 / static_cast<double>(m);

  // the queue: phase 1's yields in W order, then the cascades they cause, first in first
  // out; an entry's kicked columns are drawn as it is queued, so that their data can be
  // fetched a few yields ahead of its turn (the random reads of the element arrays are
  // most of a yield's cost)
  struct Entry {
    int32_t wp;
    float ty;
    int64_t row;
    int32_t col[3];
  };
  thread_local std::vector<Entry> queue;
  queue.clear();
  auto push = [&](int32_t wp, float ty) {
    Entry en{wp, ty, row_of(std::min<int64_t>(wi[wp], s - 1), m, inv_m), {0, 0, 0}};
    for (int kk = 0; kk < 3; ++kk) en.col[kk] = rng.below(static_cast<int32_t>(m));
    queue.push_back(en);
  };
  auto target = [&](const Entry& en, int kk, int64_t& trow) {
    trow = (en.row + kk - 1 + n) % n;
    return trow * m + en.col[kk];
  };
  constexpr size_t AHEAD = 8;
  auto prefetch = [&](size_t at) {
    if (at >= queue.size()) return;
    int64_t trow;
    for (int kk = 0; kk < 3; ++kk) {
      const int64_t tgt = target(queue[at], kk, trow);
      jy::prefetch(&slot[tgt]);
      jy::prefetch(&l_rel[tgt]);
      if (per_element) jy::prefetch(&thr[tgt]);
    }
  };
  // phase 1: every member along its unkicked path over [0, h] (pass1), then those whose
  // clock ran out queued in list order
  thread_local std::vector<int32_t> ran_out;
  thread_local std::vector<float> ran_out_ck;
  ran_out.resize(static_cast<size_t>(wlen) + 8);
  ran_out_ck.resize(static_cast<size_t>(wlen) + 8);
  const Pass1 p1{wi, wl, wc, wthr, per_element, ge, gd, h, h_tau0, s, m,
                 ran_out.data(), ran_out_ck.data()};
  const int64_t ny = pass1(p1, wlen);
  for (int64_t c = 0; c < ny; ++c) {
    const int64_t j = ran_out[c];
    const int64_t row = row_of(std::min<int64_t>(wi[j], s - 1), m, inv_m);
    const float x1 = wl[j] + ge[row];
    const float x0 = x1 - gd[row] * h;
    push(static_cast<int32_t>(j), std::min(entry_time(x0, x1, h, lc_at(j)) + ran_out_ck[c] * tau0, h));
  }
  const int64_t qlen = static_cast<int64_t>(queue.size());
  const auto t_phase2 = std::chrono::steady_clock::now();
  for (size_t at = 0; at < AHEAD; ++at) prefetch(at);

  for (size_t head = 0; head < queue.size(); ++head) {
    prefetch(head + AHEAD);
    const Entry en = queue[head];  // a copy: push() may reallocate the queue
    const int32_t wp = en.wp;
    const float ty = en.ty;
    if (++events > max_events) { over = true; break; }
    const int64_t row = en.row;
    // yield: the strain released, reborn at ty (l = 0) and advected to the step end
    const float after = gd[row] * (h - ty);
    const float l_y = wl[wp] + ge[row] - after;
    wl[wp] = after - ge[row];
    wc[wp] = rng.exponential();
    if (per_element) wthr[wp] = std::sqrt(2.0f * (xg * rng.exponential()) / k);
    const float decay = std::exp(-decay_rate * (h - ty));
    jumps[2 * row] += -static_cast<double>(l_y);
    jumps[2 * row + 1] += -static_cast<double>(l_y) * static_cast<double>(decay);
    const float rest = h - ty;
    for (int kk = 0; kk < 3; ++kk) {
      int64_t trow;
      const int64_t tgt = target(en, kk, trow);
      const float kick = w * l_y * kw[kk];
      jumps[2 * trow] += static_cast<double>(kick);
      jumps[2 * trow + 1] += static_cast<double>(kick) * static_cast<double>(decay);
      int32_t tp = slot[tgt];
      if (tp >= 0) {
        wl[tp] += kick;
      } else {
        // an outsider: joins W if kicked to within its streamline's margin of threshold
        l_rel[tgt] += kick;
        const float lt = l_rel[tgt];
        const float thr_t = thr_at(tgt);
        if (!((thr_t - std::fabs(lt + gref[trow])) < margin[trow] + 1e-6f)) continue;
        if (wlen >= cap) { over = true; continue; }
        tp = static_cast<int32_t>(wlen++);
        wi[tp] = static_cast<int32_t>(tgt);
        wl[tp] = lt;
        wc[tp] = clock[tgt];  // an outsider's clock is untouched within a step
        if (per_element) wthr[tp] = thr_t;
        slot[tgt] = tp;
      }
      // the clock left at the kick (what the unkicked path would have spent over the rest
      // of the step given back), spent along the kicked path; a member already queued
      // (clock BIG) keeps its yield
      const float xe = wl[tp] + ge[trow];
      const float xn = xe - gd[trow] * rest;  // just after the kick
      const float xo = xn - kick;             // where it would have been unkicked
      const float lc = lc_at(tp);
      const float ck = wc[tp] + above_time(xo, xo + gd[trow] * rest, rest, lc) / tau0;
      const float left = ck - above_time(xn, xe, rest, lc) / tau0;
      if (left <= 0.0f) {
        wc[tp] = BIG;
        push(tp, std::min(ty + entry_time(xn, xe, rest, lc) + ck * tau0, h));
      } else {
        wc[tp] = left;
      }
    }
  }
  wlen_p[0] = static_cast<int32_t>(wlen);
  stats[0] = over ? 1 : 0;
  stats[1] = static_cast<int32_t>(std::min<int64_t>(events, INT32_MAX));
  stats[2] = copies;
  if (std::getenv("JAXYIELD_NATIVE_DEBUG")) {  // one line a call: for profiling by hand
    const double us = std::chrono::duration<double, std::micro>(std::chrono::steady_clock::now() - t_start).count();
    const double us1 = std::chrono::duration<double, std::micro>(t_phase2 - t_start).count();
    std::fprintf(stderr, "athermal_queue: %lld first, %lld yields, %d copies, W %lld, %.0f us (phase 1 %.0f us)\n",
                 static_cast<long long>(qlen), static_cast<long long>(events), copies,
                 static_cast<long long>(wlen), us, us1);
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JyAthermalQueue, AthermalQueueImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // l_rel
                                  .Arg<ffi::AnyBuffer>()  // slot
                                  .Arg<ffi::AnyBuffer>()  // wi
                                  .Arg<ffi::AnyBuffer>()  // wl
                                  .Arg<ffi::AnyBuffer>()  // wc
                                  .Arg<ffi::AnyBuffer>()  // wthr (per list entry, or the one threshold)
                                  .Arg<ffi::AnyBuffer>()  // wlen
                                  .Arg<ffi::AnyBuffer>()  // clock
                                  .Arg<ffi::AnyBuffer>()  // thr (per element, or the one threshold)
                                  .Arg<ffi::AnyBuffer>()  // rowpar (4, n)
                                  .Arg<ffi::AnyBuffer>()  // par (6,)
                                  .Arg<ffi::AnyBuffer>()  // seed (2,)
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()  // jumps (n, 2) float64
                                  .Ret<ffi::AnyBuffer>());  // stats: (overflow, yields, copied buffers)
