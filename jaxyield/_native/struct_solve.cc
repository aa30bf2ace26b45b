// The linear solve of the fluidity model's implicit stages (jaxyield/_structured.py), as
// two XLA FFI custom calls on the CPU, float64:
//   struct_factor  the LU factorisation with partial pivoting of the tau block's Schur
//                  complement (tridiagonal: lo, d, up of each batch member), once a step;
//   struct_solve   (S + u w^T) x = r with that factorisation: sigma eliminated (its block
//                  is diagonal), the tridiagonal solved from its factors, Sherman-Morrison's
//                  correction along S^-1 u; what _structured._solve_m does, in one pass.
// A chord iteration then costs one call instead of LAPACK's gtsv (which factorises on
// every call and overwrites copies of its operands) and the handful of small XLA
// operations around it.  The factorisation is LAPACK's gttrf (row interchanges where the
// sub-diagonal entry is the larger), so the solve is as stable as gtsv's.  Leading
// dimensions are batch members (vmap broadcasts them: vmap_method="broadcast_all").

#include <cmath>
#include <cstdint>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// Rows of a member's factor block (5, n): the multipliers of L (entry i for row i + 1),
// 1 / U's diagonal, U's first and second super-diagonals, and 1 where rows i and i + 1
// were interchanged.
enum { kMul = 0, kInv = 1, kU1 = 2, kU2 = 3, kSwap = 4 };

void factor_one(const double* lo, const double* di, const double* up, int64_t n, double* f) {
  double* mul = f + kMul * n;
  double* inv = f + kInv * n;
  double* u1 = f + kU1 * n;
  double* u2 = f + kU2 * n;
  double* swap = f + kSwap * n;
  // d: U's diagonal as it is formed (kept in inv until inverted)
  double* d = inv;
  for (int64_t i = 0; i < n; ++i) {
    d[i] = di[i];
    u1[i] = i + 1 < n ? up[i] : 0.0;
    u2[i] = 0.0;
    mul[i] = 0.0;
    swap[i] = 0.0;
  }
  for (int64_t i = 0; i + 1 < n; ++i) {
    const double sub = lo[i + 1];  // row i + 1's entry on x_i
    if (std::fabs(d[i]) >= std::fabs(sub)) {
      const double fact = d[i] != 0.0 ? sub / d[i] : 0.0;
      mul[i] = fact;
      d[i + 1] -= fact * u1[i];
    } else {  // interchange rows i and i + 1
      const double fact = d[i] / sub;
      d[i] = sub;
      mul[i] = fact;
      const double t = u1[i];
      u1[i] = d[i + 1];
      d[i + 1] = t - fact * d[i + 1];
      if (i + 2 < n) {
        u2[i] = u1[i + 1];
        u1[i + 1] = -fact * u1[i + 1];
      }
      swap[i] = 1.0;
    }
  }
  for (int64_t i = 0; i < n; ++i) inv[i] = 1.0 / d[i];
}

// x = A^-1 b for the b members' factors f (member k at f + 5 n k) and right-hand sides
// (member k at b + stride k; overwritten by x).  The members go in the inner loops: each
// member's recurrences are chains of dependent operations, and interleaving the members
// keeps several chains in flight (about twice as fast as one member after another for
// 10 members of 300 cells).
void lu_solve(const double* f, int64_t n, int64_t nb, double* b, int64_t stride) {
  for (int64_t i = 0; i + 1 < n; ++i) {
    for (int64_t k = 0; k < nb; ++k) {
      const double* fk = f + 5 * n * k;
      double* bk = b + stride * k;
      // rows i and i + 1 interchanged where swap is set (without a branch)
      const bool sw = fk[kSwap * n + i] != 0.0;
      const double b0 = bk[i], b1 = bk[i + 1];
      const double first = sw ? b1 : b0;
      bk[i] = first;
      bk[i + 1] = (sw ? b0 : b1) - fk[kMul * n + i] * first;
    }
  }
  for (int64_t k = 0; k < nb; ++k) {
    const double* fk = f + 5 * n * k;
    double* bk = b + stride * k;
    bk[n - 1] *= fk[kInv * n + n - 1];
    if (n > 1) bk[n - 2] = (bk[n - 2] - fk[kU1 * n + n - 2] * bk[n - 1]) * fk[kInv * n + n - 2];
  }
  for (int64_t i = n - 3; i >= 0; --i) {
    for (int64_t k = 0; k < nb; ++k) {
      const double* fk = f + 5 * n * k;
      double* bk = b + stride * k;
      bk[i] = (bk[i] - fk[kU1 * n + i] * bk[i + 1] - fk[kU2 * n + i] * bk[i + 2]) * fk[kInv * n + i];
    }
  }
}

ffi::Error FactorImpl(ffi::Buffer<ffi::F64> lo, ffi::Buffer<ffi::F64> di, ffi::Buffer<ffi::F64> up,
                      ffi::ResultBuffer<ffi::F64> out) {
  const auto dims = di.dimensions();
  if (dims.size() < 1) return ffi::Error::InvalidArgument("struct_factor: rank 0");
  const int64_t n = dims.back();
  const int64_t b = n > 0 ? static_cast<int64_t>(di.element_count()) / n : 0;
  if (n < 1 || lo.element_count() != di.element_count() || up.element_count() != di.element_count() ||
      out->element_count() != static_cast<size_t>(5 * n * b))
    return ffi::Error::InvalidArgument("struct_factor: bad sizes");
  for (int64_t k = 0; k < b; ++k)
    factor_one(lo.typed_data() + k * n, di.typed_data() + k * n, up.typed_data() + k * n, n,
               out->typed_data() + 5 * k * n);
  return ffi::Error::Success();
}

ffi::Error SolveImpl(ffi::Buffer<ffi::F64> fac, ffi::Buffer<ffi::F64> ratio, ffi::Buffer<ffi::F64> dss,
                     ffi::Buffer<ffi::F64> dst, ffi::Buffer<ffi::F64> w, ffi::Buffer<ffi::F64> su,
                     ffi::Buffer<ffi::F64> den, ffi::Buffer<ffi::F64> r, ffi::ResultBuffer<ffi::F64> out) {
  const auto dims = ratio.dimensions();
  if (dims.size() < 1) return ffi::Error::InvalidArgument("struct_solve: rank 0");
  const int64_t n = dims.back();
  const int64_t b = n > 0 ? static_cast<int64_t>(ratio.element_count()) / n : 0;
  const size_t bn = static_cast<size_t>(b * n);
  if (n < 1 || fac.element_count() != 5 * bn || dss.element_count() != bn || dst.element_count() != bn ||
      w.element_count() != 2 * bn || su.element_count() != 2 * bn || den.element_count() != static_cast<size_t>(b) ||
      r.element_count() != 2 * bn || out->element_count() != 2 * bn)
    return ffi::Error::InvalidArgument("struct_solve: bad sizes");
  double* x = out->typed_data();
  for (int64_t k = 0; k < b; ++k) {  // the tau rows with sigma eliminated
    const double* rs = r.typed_data() + 2 * k * n;
    const double* rk = ratio.typed_data() + k * n;
    double* xt = x + 2 * k * n + n;
    for (int64_t i = 0; i < n; ++i) xt[i] = rs[n + i] - rk[i] * rs[i];
  }
  lu_solve(fac.typed_data(), n, b, x + n, 2 * n);
  for (int64_t k = 0; k < b; ++k) {  // sigma back-substituted, then Sherman-Morrison
    const double* rs = r.typed_data() + 2 * k * n;
    const double* ds = dss.typed_data() + k * n;
    const double* dt = dst.typed_data() + k * n;
    const double* ws = w.typed_data() + 2 * k * n;
    const double* us = su.typed_data() + 2 * k * n;
    double* xs = x + 2 * k * n;
    double* xt = xs + n;
    double c = 0.0;
    for (int64_t i = 0; i < n; ++i) {
      xs[i] = (rs[i] - dt[i] * xt[i]) / ds[i];
      c += ws[i] * xs[i] + ws[n + i] * xt[i];
    }
    c /= den.typed_data()[k];
    for (int64_t i = 0; i < 2 * n; ++i) xs[i] -= c * us[i];
  }
  return ffi::Error::Success();
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JyStructFactor, FactorImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F64>>()  // lo (..., n): lo[0] unused
                                  .Arg<ffi::Buffer<ffi::F64>>()  // d (..., n)
                                  .Arg<ffi::Buffer<ffi::F64>>()  // up (..., n): up[n-1] unused
                                  .Ret<ffi::Buffer<ffi::F64>>());  // factors (..., 5, n)

XLA_FFI_DEFINE_HANDLER_SYMBOL(JyStructSolve, SolveImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F64>>()  // factors (..., 5, n)
                                  .Arg<ffi::Buffer<ffi::F64>>()  // ratio = dts / dss (..., n)
                                  .Arg<ffi::Buffer<ffi::F64>>()  // dss (..., n)
                                  .Arg<ffi::Buffer<ffi::F64>>()  // dst (..., n)
                                  .Arg<ffi::Buffer<ffi::F64>>()  // w (..., 2, n)
                                  .Arg<ffi::Buffer<ffi::F64>>()  // S^-1 u (..., 2, n)
                                  .Arg<ffi::Buffer<ffi::F64>>()  // 1 + w^T S^-1 u (...)
                                  .Arg<ffi::Buffer<ffi::F64>>()  // r (..., 2, n)
                                  .Ret<ffi::Buffer<ffi::F64>>());  // x (..., 2, n)
