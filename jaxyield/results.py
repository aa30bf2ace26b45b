"""What every model's kernel returns (:class:`Curves`, a pytree of arrays only), the
status codes, and the one Python-level result class (:class:`Run`).

Status codes (``Curves.status``, one per run and seed; ``Status(code).name`` reads them):

    0 OK              the run finished and every saved value is finite
    1 MAX_STEPS       the stepper hit its step cap before the end of the window
    2 NONFINITE       a saved stress or banding value is NaN or infinite
    3 QUEUE_OVERFLOW  an ensemble's yield processing overflowed its per-step budget
    4 SOLVER_FAILED   the ODE/SDE solver failed otherwise (e.g. its Newton iteration)

A solver's own failure takes precedence over NONFINITE (a run stopped at its step cap
leaves infinite fill values behind, and its cause is the cap).
"""

from __future__ import annotations

import enum
import json
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import observables as obs


class Status(enum.IntEnum):
    OK = 0
    MAX_STEPS = 1
    NONFINITE = 2
    QUEUE_OVERFLOW = 3
    SOLVER_FAILED = 4
    WINDOW = 5  # the run finished, but its window or save grid does not resolve the peak


STATUS_HINTS = {
    Status.MAX_STEPS: "the stepper reached its step cap (raise max_steps / --max-steps, or shorten the window)",
    Status.NONFINITE: "the state became non-finite (NaN/inf): check the parameters against the method's stability limits",
    Status.QUEUE_OVERFLOW: "yields overflowed the per-step budget (raise chunk, or use smaller steps)",
    Status.SOLVER_FAILED: "the implicit solver failed to converge (try a smaller rtol)",
    Status.WINDOW: "the window ends before the curve falls past its peak, or the saves are too coarse to resolve "
                   "it: peak, overshoot, S_max and B_max are not the curve's (lengthen strain_max, or refine dstrain)",
}


def window_status(status, strain, stress, tail):
    """``status`` (numpy, per curve) with WINDOW where a run that finished OK does not
    resolve its peak (:func:`jaxyield.observables.peak_resolved`)."""
    status = np.array(status, np.int32, copy=True)
    with np.errstate(invalid="ignore", over="ignore"):
        ok = np.asarray(obs.peak_resolved(np.asarray(stress), tail))
    status[(status == Status.OK) & ~ok] = Status.WINDOW
    return status


class Curves(eqx.Module):
    """Saved curves of a run: arrays only, so every result of a kernel has one treedef.

    strain (T,): mean strain gdot*t at the saves; stress (..., T): total stress Sigma [G];
    banding (..., T): the model's degree of banding B(gamma) (0 for homogeneous runs);
    n_steps (...,) int: steps the stepper took; status (...,) int32: a :class:`Status`
    code.  Leading axes are batch axes (seeds) when the kernel is vmapped."""

    strain: jax.Array
    stress: jax.Array
    banding: jax.Array
    n_steps: jax.Array
    status: jax.Array

    @property
    def ok(self):
        return self.status == Status.OK

    def observables(self, tail=0.1):
        """Scalar observables of the curves (see :func:`jaxyield.observables.summarize`)."""
        return obs.summarize(self.strain, self.stress, self.banding, tail)


def make_curves(strain, stress, banding, n_steps, status=None):
    """Curves with the status completed: a run reported OK by its stepper whose saved
    values are not all finite gets NONFINITE (every method goes through here)."""
    finite = jnp.all(jnp.isfinite(stress), axis=-1) & jnp.all(jnp.isfinite(banding), axis=-1)
    status = jnp.zeros(jnp.shape(finite), jnp.int32) if status is None else jnp.asarray(status, jnp.int32)
    status = jnp.where((status == Status.OK) & ~finite, jnp.int32(Status.NONFINITE), status)
    return Curves(strain, stress, banding, jnp.asarray(n_steps).astype(jnp.int64), status)


def solver_status(result):
    """Status code from a diffrax RESULTS value."""
    import diffrax as dfx

    return jnp.where(result == dfx.RESULTS.successful, jnp.int32(Status.OK),
                     jnp.where(result == dfx.RESULTS.max_steps_reached, jnp.int32(Status.MAX_STEPS),
                               jnp.int32(Status.SOLVER_FAILED)))


def _num(x):
    """JSON-safe float: NaN and infinities become None (printed as null)."""
    x = float(x)
    return x if math.isfinite(x) else None


def json_safe(obj):
    """A copy of ``obj`` with every non-finite float replaced by None."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (float, np.floating)):
        return _num(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def dumps(obj, **kw):
    """json.dumps that never writes NaN/Infinity tokens (they become null)."""
    return json.dumps(json_safe(obj), allow_nan=False, **kw)


# the observables that are flags (a run's summary: True where every finished seed has it)
FLAGS = ("peak_found", "steady_settled")
# a sentence for a flag that is False and is not already a failure: peak_found False is
# either a curve with no overshoot that settles (nothing to warn of) or Status.WINDOW
WARNINGS = dict(
    steady_settled="the stress has not settled where the steady state is read (the tail still drifts): "
                   "steady_stress and overshoot are uncertain (lengthen strain_max)")


class Run:
    """One state point of any model over K seeds: curves, per-seed status, timings.

    Attributes: ``model`` (registry name), ``params`` (the model's parameter Module),
    ``strain`` (T,), ``stress`` and ``banding`` (K, T), ``n_steps`` and ``status`` (K,)
    as numpy arrays; ``config`` (settings: method, streamlines, ...), ``wall_s`` (seconds,
    compilation included) and ``compile_s`` (the compilation part); ``steady``, where the
    model knows the exact long-time stress of a deterministic homogeneous curve, replaces
    the tail mean in steady_stress and overshoot (else None).  Failed seeds are never
    averaged in: :meth:`summary` reports how many failed and why, and takes its means over
    the seeds that finished (None when none did)."""

    def __init__(self, model, params, curves: Curves, *, config, wall_s, compile_s, tail,
                 reported, banding_measure, steady=None, steady_settled=None, steady_source="exact"):
        self.model = model
        self.params = params
        curves = jax.tree_util.tree_map(np.asarray, curves)
        # a finished run whose window does not resolve its peak is not OK (Status.WINDOW)
        status = window_status(curves.status, curves.strain, curves.stress, tail)
        self.curves = Curves(curves.strain, curves.stress, curves.banding, curves.n_steps, status)
        self.config = dict(config)
        self.wall_s = float(wall_s)
        self.compile_s = float(compile_s)
        self.tail = float(tail)
        self.reported = tuple(reported)
        self.banding_measure = banding_measure
        self.steady = None if steady is None else float(steady)  # exact long-time stress, if known
        # where that long-time stress comes from, and (for one read off the curve itself)
        # whether it had settled (False: a window too short to tell)
        self.steady_source = "measured" if steady is None else str(steady_source)
        self.steady_settled = None if steady is None or steady_settled is None else bool(steady_settled)

    strain = property(lambda self: self.curves.strain)
    stress = property(lambda self: self.curves.stress)
    banding = property(lambda self: self.curves.banding)
    n_steps = property(lambda self: self.curves.n_steps)
    status = property(lambda self: self.curves.status)

    @property
    def ok(self):
        """(K,) bool: True where the seed finished with status OK."""
        return self.curves.status == Status.OK

    @property
    def finished(self):
        """(K,) bool: True where the stepper finished (OK, or WINDOW: the run is whole but its
        window or saves do not resolve the peak)."""
        return (self.curves.status == Status.OK) | (self.curves.status == Status.WINDOW)

    @property
    def n_seeds(self):
        return int(self.curves.stress.shape[0])

    def observables(self, tail=None):
        """Per-seed scalar observables, each a numpy array of shape (K,) (failed seeds
        included as computed: check :attr:`ok`)."""
        from ._runtime import x64

        with x64(), np.errstate(invalid="ignore", over="ignore"):  # failed seeds may hold NaN/inf
            o = obs.summarize(self.strain, self.stress, self.banding, self.tail if tail is None else tail,
                              steady=self.steady)
            if self.steady_settled is not None:
                o["steady_settled"] = np.full(np.shape(o["peak_stress"]), self.steady_settled)
            return {k: np.asarray(v) for k, v in o.items()}

    def failures(self):
        """{status name: number of seeds} for the seeds that did not finish OK."""
        codes, counts = np.unique(self.status[~self.ok], return_counts=True)
        return {Status(int(c)).name: int(n) for c, n in zip(codes, counts)}

    def failure_message(self):
        """One line naming how many seeds failed and each cause, or None if none did."""
        fail = self.failures()
        if not fail:
            return None
        parts = [f"{STATUS_HINTS[Status[name]]} [{name}: {n} seed(s)]" for name, n in fail.items()]
        return f"{sum(fail.values())} of {self.n_seeds} seed(s) failed: " + "; ".join(parts)

    def summary(self):
        """JSON-ready dict: parameters, settings, means of the observables over the seeds
        that finished OK (std of S_max and B_max when more than one; the flags peak_found
        and steady_settled: True where every such seed has them), ``steady_source``
        ("exact", "measured" on each seed's tail, or the deterministic curve's own
        "long-time limit"), ``warnings`` (a sentence per flag that is False), ``n_seeds``,
        ``n_failed``, ``failures`` ({status name: count}), ``status`` (the first failing
        status name, or "OK"; WINDOW where the window does not resolve the peak: the
        observables read at the peak are then None), ``ok`` (no seed failed), ``n_steps`` (max over seeds),
        ``wall_s``, ``compile_s``.  Non-finite values come out as None."""
        good = self.ok
        # where the window does not resolve the peak, what does not depend on it is kept
        ran = good | (self.curves.status == Status.WINDOW)
        o = self.observables()
        out = dict(model=self.model, **{n: float(getattr(self.params, n)) for n in self.reported},
                   **self.config)
        for name, v in o.items():
            use = good if name in obs.PEAK_OBSERVABLES else ran
            if name in FLAGS:
                out[name] = bool(np.all(v[use])) if use.any() else None
            else:
                out[name] = _num(np.mean(v[use])) if use.any() else None
        out["steady_source"] = self.steady_source
        out["warnings"] = [WARNINGS[k] for k in WARNINGS if out.get(k) is False]
        if good.sum() > 1:
            out["S_max_std"] = _num(np.std(o["S_max"][good], ddof=1))
            out["B_max_std"] = _num(np.std(o["B_max"][good], ddof=1))
        fail = self.failures()
        out.update(n_seeds=self.n_seeds, n_failed=int((~good).sum()), failures=fail,
                   status=next(iter(fail), "OK"), n_steps=int(np.max(self.n_steps)),
                   ok=bool(good.all()), wall_s=self.wall_s, compile_s=self.compile_s)
        return json_safe(out)

    def to_xarray(self):
        """The run as an ``xarray.Dataset``: stress and banding over (seed, strain), the
        observables, n_steps and status over seed; parameters, settings and units in attrs."""
        import xarray as xr

        from ._version import __version__

        o = self.observables()
        seed = np.arange(self.n_seeds)
        data = dict(
            stress=(("seed", "strain"), self.stress, dict(long_name="total shear stress Sigma", units="G")),
            banding=(("seed", "strain"), self.banding, dict(long_name=f"degree of banding B ({self.banding_measure})")),
            n_steps=("seed", self.n_steps, dict(long_name="stepper steps")),
            status=("seed", self.status, dict(long_name="status code", flag_values=[int(s) for s in Status],
                                              flag_meanings=" ".join(s.name for s in Status))),
        )
        for name, v in o.items():
            data[name] = ("seed", v)
        attrs = dict(model=self.model, jaxyield_version=__version__, tail=self.tail,
                     **{n: float(getattr(self.params, n)) for n in _param_names(self.params)},
                     **{k: ("" if v is None else v) for k, v in self.config.items()})
        return xr.Dataset(data, coords=dict(strain=("strain", self.strain, dict(long_name="mean strain gdot*t")),
                                            seed=seed), attrs=attrs)

    def __repr__(self):
        return (f"Run(model={self.model!r}, seeds={self.n_seeds}, points={self.strain.shape[0]}, "
                f"ok={int(self.ok.sum())}/{self.n_seeds}, wall_s={self.wall_s:.3g})")


def _param_names(params):
    import dataclasses

    return [f.name for f in dataclasses.fields(params)]


def trim(curves: Curves, t):
    """The first ``t`` saved points of (batched) curves: drops the padding of a save grid,
    and the batch copies of the strain grid that vmap stacks."""
    strain = curves.strain
    while strain.ndim > 1:
        strain = strain[0]
    return Curves(strain[:t], curves.stress[..., :t], curves.banding[..., :t],
                  curves.n_steps, curves.status)
