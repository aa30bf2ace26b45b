// The thermal yield queue of the fast ensemble stepper (phase 2 of one step), as an XLA
// FFI custom call on the CPU.  It does what the chunked queue loop of
// jaxyield/_fast_step.py:step does for a thermal law (SGR at x > 0), one yield at a
// time in exact time order (a binary heap), so it needs no chunk cut and no second queue.
// Units: time in tau0 units as in the Python code (h, ty, rest), clocks in Exp(1) units of
// the integrated hazard, strains in units of the yield strain, float32 per element.
//
// Why native code: the chunked loop costs about 1.5 us a yield in some 380 small XLA
// operations; here a yield costs about 0.5 us (0.16 us on a faster machine of the same
// kind), most of it waiting for the kicked elements' data (random reads of the
// 1.6M-element arrays).  So a yield draws its three kicked elements first and prefetches
// their data while its rebirth is computed (13-19% less).  Tried and not
// kept, no gain measured: prefetching the kicked elements a few yields ahead, the next
// event's list entry, the kicked members' list entries, 2 MB pages for the element arrays
// (madvise), and phase 1 (the pass over W) in here; docs/models/sgr.md, "Native queue".
// Compiled with the package (setup.py) against the FFI headers that jaxlib ships;
// module.cc hands the handler to Python.

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <functional>
#include <queue>
#include <utility>
#include <vector>

#include "xla/ffi/api/ffi.h"
#include "queue_common.h"

namespace ffi = xla::ffi;

namespace {

using jy::above_time;
using jy::BIG;
using jy::inplace;
using jy::Rng;

struct Law {
  float x, k, tau0;
  float log_rate(float l, float E) const {
    float xs = std::max(x, 1e-30f);
    float v = (0.5f * k * l * l - E) / xs;
    return std::min(std::max(v, -80.0f), 0.0f);
  }
  float threshold(float E) const { return std::sqrt(2.0f * std::max(E, 0.0f) / k); }
};


float mean_exp(float a, float b) {
  float d = std::fabs(b - a);
  float f = d > 1e-4f ? -std::expm1(-d) / d : 1.0f - 0.5f * d;
  return std::exp(std::max(a, b)) * f;
}

// tau0 x the integrated hazard along the linear path x0 -> x1 taking dur
float hazard(const Law& law, float x0, float x1, float dur, float E) {
  float up = above_time(x0, x1, dur, law.threshold(E));
  return up + (dur - up) * mean_exp(law.log_rate(x0, E), law.log_rate(x1, E));
}

// first t in [0, dur] with int_0^t exp(a + (b - a) s / dur) ds = c (dur if never)
float grow_time(float c, float dur, float a, float b) {
  float z = c * std::exp(-a);
  float sl = (b - a) / std::max(dur, 1e-30f);
  float q = sl * z;
  float t;
  if (std::fabs(q) < 1e-4f) {
    t = z * (1.0f - 0.5f * q);
  } else {
    t = std::log1p(std::max(q, -1.0f)) / (sl == 0.0f ? 1.0f : sl);
  }
  if (std::isfinite(t) && q > -1.0f) return std::min(std::max(t, 0.0f), dur);
  return dur;
}

// the instant in [0, dur] at which the hazard along the path reaches c [time]
float hit(const Law& law, float x0, float x1, float dur, float E, float c) {
  float a = law.log_rate(x0, E), b = law.log_rate(x1, E);
  float up = above_time(x0, x1, dur, law.threshold(E));
  float low = dur - up;
  if (a >= 0.0f) return c <= up ? c : up + grow_time(c - up, low, 0.0f, b);
  float low_hazard = low * mean_exp(a, b);
  return c <= low_hazard ? grow_time(c, low, a, b) : low + (c - low_hazard);
}


// Sorts the first yields by instant, ties by W position: (qty, qpos) come in ascending
// position (phase 1's order), so a stable LSD radix sort on the instants' bits (>= 0, so
// they order as their bits do; the sign bit cleared, as XLA's sort key did) gives that
// order.  Three passes of 11 bits: a few times cheaper than XLA's sort of a padded window.
void sort_first(const float* qty, const int32_t* qpos, int64_t n, std::vector<uint32_t>& key,
                std::vector<int32_t>& pos) {
  thread_local std::vector<uint32_t> k2;
  thread_local std::vector<int32_t> p2;
  key.resize(n);
  pos.resize(n);
  k2.resize(n);
  p2.resize(n);
  for (int64_t j = 0; j < n; ++j) {
    uint32_t b;
    std::memcpy(&b, &qty[j], 4);
    key[j] = b & 0x7FFFFFFFu;
    pos[j] = qpos[j];
  }
  for (int shift = 0; shift < 33; shift += 11) {
    int64_t count[2049] = {0};
    for (int64_t j = 0; j < n; ++j) ++count[((key[j] >> shift) & 2047u) + 1];
    for (int d = 0; d < 2048; ++d) count[d + 1] += count[d];
    for (int64_t j = 0; j < n; ++j) {
      const int64_t at = count[(key[j] >> shift) & 2047u]++;
      k2[at] = key[j];
      p2[at] = pos[j];
    }
    key.swap(k2);
    pos.swap(p2);
  }
}


ffi::Error ThermalQueueImpl(ffi::AnyBuffer l_rel_in, ffi::AnyBuffer clock_in, ffi::AnyBuffer slot_in,
                            ffi::AnyBuffer wi_in, ffi::AnyBuffer wl_in, ffi::AnyBuffer wc_in,
                            ffi::AnyBuffer wq_in, ffi::AnyBuffer wthr_in, ffi::AnyBuffer wlen_in,
                            ffi::AnyBuffer thr_b, ffi::AnyBuffer qpos_b, ffi::AnyBuffer qty_b,
                            ffi::AnyBuffer qlen_b, ffi::AnyBuffer rowpar_b, ffi::AnyBuffer par_b,
                            ffi::AnyBuffer seed_b,
                            ffi::Result<ffi::AnyBuffer> l_rel_out, ffi::Result<ffi::AnyBuffer> clock_out,
                            ffi::Result<ffi::AnyBuffer> slot_out, ffi::Result<ffi::AnyBuffer> wi_out,
                            ffi::Result<ffi::AnyBuffer> wl_out, ffi::Result<ffi::AnyBuffer> wc_out,
                            ffi::Result<ffi::AnyBuffer> wq_out, ffi::Result<ffi::AnyBuffer> wthr_out,
                            ffi::Result<ffi::AnyBuffer> wlen_out, ffi::Result<ffi::AnyBuffer> jumps_out,
                            ffi::Result<ffi::AnyBuffer> stats_out) {
  const auto t_start = std::chrono::steady_clock::now();
  int copies = 0;
  float* l_rel = inplace<float>(l_rel_in, l_rel_out, copies);
  float* clock = inplace<float>(clock_in, clock_out, copies);
  int32_t* slot = inplace<int32_t>(slot_in, slot_out, copies);
  int32_t* wi = inplace<int32_t>(wi_in, wi_out, copies);
  float* wl = inplace<float>(wl_in, wl_out, copies);
  float* wc = inplace<float>(wc_in, wc_out, copies);
  float* wq = inplace<float>(wq_in, wq_out, copies);
  float* wthr = inplace<float>(wthr_in, wthr_out, copies);
  int32_t* wlen_p = inplace<int32_t>(wlen_in, wlen_out, copies);
  const float* thr = thr_b.typed_data<float>();
  const int32_t* qpos_u = qpos_b.typed_data<int32_t>();  // unsorted (W order)
  const float* qty_u = qty_b.typed_data<float>();
  const int64_t qlen = qlen_b.typed_data<int32_t>()[0];
  const float* rowpar = rowpar_b.typed_data<float>();
  const float* par = par_b.typed_data<float>();
  const uint32_t* seed = seed_b.typed_data<uint32_t>();
  double* jumps = jumps_out->typed_data<double>();
  int32_t* stats = stats_out->typed_data<int32_t>();

  const int64_t s = static_cast<int64_t>(l_rel_in.element_count());
  const int64_t cap = static_cast<int64_t>(wi_in.element_count());
  const int64_t n = static_cast<int64_t>(rowpar_b.element_count()) / 4;
  if (n < 1 || s % n != 0) return ffi::Error::InvalidArgument("thermal_queue: bad sizes");
  const int64_t m = s / n;
  const float* ge = rowpar;
  const float* gd = rowpar + n;
  const float* gref = rowpar + 2 * n;
  const float* margin = rowpar + 3 * n;
  const float h = par[0], tau0 = par[1], w = par[5], decay_rate = par[6], t_left = par[7];
  const Law law{par[2], par[3], tau0};
  const float xg = par[4];
  const float kw[3] = {-1.0f, 2.0f, -1.0f};
  Rng rng((static_cast<uint64_t>(seed[0]) << 32) | seed[1]);

  std::fill(jumps, jumps + 2 * n, 0.0);
  int64_t wlen = wlen_p[0];
  bool over = false;
  int64_t events = 0;
  const int64_t max_events = 8 * s + 1024;  // an endless same-instant avalanche is an error

  // the first yields in time order (phase 1 found them in W order)
  thread_local std::vector<uint32_t> fkey;
  thread_local std::vector<int32_t> fpos;
  sort_first(qty_u, qpos_u, qlen, fkey, fpos);
  auto first_t = [&](int64_t j) {
    float t;
    std::memcpy(&t, &fkey[j], 4);
    return t;
  };

  // later yields (cascades, re-yields): a min-heap of (instant, W position), merged with
  // the sorted first yields
  using Entry = std::pair<float, int32_t>;
  std::priority_queue<Entry, std::vector<Entry>, std::greater<Entry>> heap;
  int64_t head = 0;

  auto push = [&](float t, int32_t pos) { heap.emplace(t, pos); };

  while (head < qlen || !heap.empty()) {
    float ty;
    int32_t wp;
    if (head < qlen && (heap.empty() || first_t(head) <= heap.top().first)) {
      ty = first_t(head);
      wp = fpos[head];
      ++head;
    } else {
      ty = heap.top().first;
      wp = heap.top().second;
      heap.pop();
    }
    if (!(wc[wp] >= 0.5f * BIG && wq[wp] == ty)) continue;  // cancelled by a kick
    if (++events > max_events) { over = true; break; }
    const int64_t e = std::min<int64_t>(wi[wp], s - 1);
    const int64_t row = e / m;
    // the kicked elements (one on each of rows n-1, n, n+1), drawn first so that their data
    // is on its way while the rebirth is computed: those random reads are most of a
    // yield's cost (perf: about 70% of the kernel's samples follow them)
    int64_t trows[3], tgts[3];
    for (int kk = 0; kk < 3; ++kk) {
      trows[kk] = (row + kk - 1 + n) % n;
      tgts[kk] = trows[kk] * m + rng.below(static_cast<int32_t>(m));
      __builtin_prefetch(&slot[tgts[kk]]);
      __builtin_prefetch(&l_rel[tgts[kk]]);
      __builtin_prefetch(&thr[tgts[kk]]);
      __builtin_prefetch(&clock[tgts[kk]]);
    }
    // yield: the strain released, reborn at ty (l = 0) and advected to the step end
    const float after = gd[row] * (h - ty);
    const float l_y = wl[wp] + ge[row] - after;
    wl[wp] = after - ge[row];
    const float fresh = rng.exponential();
    const float e_new = xg * rng.exponential();
    wthr[wp] = e_new;
    const float rest_r = h - ty;
    const float left_r = fresh - hazard(law, 0.0f, after, rest_r, e_new) / tau0;
    if (left_r <= 0.0f) {  // it yields again before the step ends
      const float t_r = std::min(ty + hit(law, 0.0f, after, rest_r, e_new, fresh * tau0), h);
      wc[wp] = BIG;
      wq[wp] = t_r;
      push(t_r, wp);
    } else {
      wc[wp] = left_r;
      wq[wp] = ty;
    }
    const float decay = std::exp(-decay_rate * (h - ty));
    jumps[2 * row] += -static_cast<double>(l_y);
    jumps[2 * row + 1] += -static_cast<double>(l_y) * static_cast<double>(decay);
    const float rest = h - ty;
    for (int kk = 0; kk < 3; ++kk) {
      const int64_t trow = trows[kk];
      const int64_t tgt = tgts[kk];
      const float kick = w * l_y * kw[kk];
      jumps[2 * trow] += static_cast<double>(kick);
      jumps[2 * trow + 1] += static_cast<double>(kick) * static_cast<double>(decay);
      int32_t tp = slot[tgt];
      bool joined = false;
      if (tp >= 0) {
        wl[tp] += kick;
      } else {
        // an outsider: joins W if its clock is within the hazard bound over the rest of the
        // horizon at its new strain, else that bound is spent from its clock
        l_rel[tgt] += kick;
        const float lt = l_rel[tgt];
        const float thr_t = thr[tgt];
        const float l_far = std::fabs(lt + gref[trow]) + margin[trow];
        const float rest_h = std::max(t_left - ty, 0.0f);
        const float bound = rest_h / tau0 * std::exp(law.log_rate(l_far, thr_t));
        if (!(clock[tgt] <= bound)) {
          clock[tgt] -= bound;
          continue;
        }
        if (wlen >= cap) { over = true; continue; }
        tp = static_cast<int32_t>(wlen++);
        wi[tp] = static_cast<int32_t>(tgt);
        wl[tp] = lt;
        wc[tp] = clock[tgt];
        wq[tp] = 0.0f;
        wthr[tp] = thr_t;
        slot[tgt] = tp;
        joined = true;
      }
      // the kicked member's clock restarts at the kick (a fresh one: its old clock is
      // conditioned by the list's bound on the unkicked path); one queued to yield at this
      // very instant keeps its yield
      float ck = wc[tp];
      if (!joined) {
        if (ck >= 0.5f * BIG && wq[tp] <= ty) continue;
        ck = rng.exponential();
      }
      const float xe = wl[tp] + ge[trow];
      const float xn = xe - gd[trow] * rest;
      const float lc = wthr[tp];
      const float left = ck - hazard(law, xn, xe, rest, lc) / tau0;
      if (left <= 0.0f) {
        const float t_new = std::min(ty + hit(law, xn, xe, rest, lc, ck * tau0), h);
        wc[tp] = BIG;
        wq[tp] = t_new;
        push(t_new, tp);
      } else {
        wc[tp] = left;
        wq[tp] = ty;  // not queued (a queue entry of an earlier decision no longer matches)
      }
    }
  }
  wlen_p[0] = static_cast<int32_t>(wlen);
  stats[0] = over ? 1 : 0;
  stats[1] = static_cast<int32_t>(std::min<int64_t>(events, INT32_MAX));
  stats[2] = copies;
  if (std::getenv("JAXYIELD_NATIVE_DEBUG")) {  // one line a call: for profiling by hand
    const double us = std::chrono::duration<double, std::micro>(std::chrono::steady_clock::now() - t_start).count();
    std::fprintf(stderr, "thermal_queue: %lld first, %lld yields, %d copies, W %lld, %.0f us\n",
                 static_cast<long long>(qlen), static_cast<long long>(events), copies,
                 static_cast<long long>(wlen), us);
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JyThermalQueue, ThermalQueueImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::AnyBuffer>()  // l_rel
                                  .Arg<ffi::AnyBuffer>()  // clock
                                  .Arg<ffi::AnyBuffer>()  // slot
                                  .Arg<ffi::AnyBuffer>()  // wi
                                  .Arg<ffi::AnyBuffer>()  // wl
                                  .Arg<ffi::AnyBuffer>()  // wc
                                  .Arg<ffi::AnyBuffer>()  // wq
                                  .Arg<ffi::AnyBuffer>()  // wthr
                                  .Arg<ffi::AnyBuffer>()  // wlen
                                  .Arg<ffi::AnyBuffer>()  // thr
                                  .Arg<ffi::AnyBuffer>()  // qpos
                                  .Arg<ffi::AnyBuffer>()  // qty
                                  .Arg<ffi::AnyBuffer>()  // qlen
                                  .Arg<ffi::AnyBuffer>()  // rowpar (4, n)
                                  .Arg<ffi::AnyBuffer>()  // par (8,)
                                  .Arg<ffi::AnyBuffer>()  // seed (2,)
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()
                                  .Ret<ffi::AnyBuffer>()  // jumps (n, 2) float64
                                  .Ret<ffi::AnyBuffer>());  // stats: (overflow, yields, copied buffers)
