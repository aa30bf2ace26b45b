"""One chunk of a sweep: its members through one compiled, vmapped (and with several
devices shard_mapped) kernel, and their per-member records."""

from __future__ import annotations

import time

import numpy as np

from .. import observables as obs
from ..models import get_model
from .plan import OBSERVABLES, _key


def _devices(n=None):
    import jax

    devs = jax.local_devices()
    return devs if n is None else devs[:n]


def _batched(model, spec, n_dev):
    """The banded kernel vmapped over members, shard_mapped over ``n_dev`` devices."""
    import jax

    method, n, opts = spec["method"], spec["streamlines"], spec["options"]
    fn = jax.vmap(lambda p, k, s: model.solve(p, k, s, method=method, streamlines=n, **opts))
    if n_dev > 1:
        from jax.sharding import PartitionSpec as P

        mesh = jax.make_mesh((n_dev,), ("batch",), axis_types=(jax.sharding.AxisType.Auto,),
                             devices=_devices(n_dev))
        # check_vma=False: diffrax's loops carry values the varying-axis check rejects
        fn = jax.shard_map(fn, mesh=mesh, in_specs=P("batch"), out_specs=P("batch"), check_vma=False)
    return fn


def run_chunk(spec):
    """Run one chunk of a sweep and return its records (a dict of numpy arrays).  ``spec``
    is plain data (a Dask task's whole input): model, kind ("banded"/"homogeneous"),
    settings and the members [(gdot, annealing value, seed index, strain_max), ...]."""
    import jax

    from .._runtime import enable_compilation_cache

    if spec.get("cache_dir"):
        enable_compilation_cache(spec["cache_dir"])
    model = get_model(spec["model"])
    members = [tuple(m) for m in spec["members"]]
    n_real = len(members)
    homogeneous = spec["kind"] == "homogeneous"
    n_dev = 1 if homogeneous else min(spec.get("devices") or len(jax.local_devices()), len(jax.local_devices()))
    device = spec.get("device")  # one local device (its index) for the whole chunk, else the default
    if device is not None:
        n_dev = 1
        with jax.default_device(jax.local_devices()[device]):
            return _run_chunk(spec, model, members, n_real, homogeneous, n_dev, device)
    return _run_chunk(spec, model, members, n_real, homogeneous, n_dev, None)


def _run_chunk(spec, model, members, n_real, homogeneous, n_dev, device):
    import jax
    import jax.numpy as jnp

    from .._runtime import compiled, save_grid, x64
    from ..results import Curves

    size = -(-max(spec["size"], n_real) // n_dev) * n_dev
    members = members + [members[-1]] * (size - n_real)  # padding: results dropped
    t0 = time.perf_counter()
    with x64():
        ps = [model.params(g, a, **spec["physical"]) for g, a, _, _ in members]
        params = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *ps)
        grids = [save_grid(sm, spec["dstrain"], spec["capacity"]) for *_, sm in members]
        strain = np.stack([g for g, _ in grids])
        t_real = [t for _, t in grids]
        out = lambda leaves: Curves(*leaves)
        if homogeneous:
            hopt = model.homogeneous_options(max(sm for *_, sm in members))
            fn = jax.vmap(lambda p, s: model.solve_homogeneous(p, s, **hopt))
            exe, comp = compiled("sweep-hom-" + model.name, tuple(sorted(hopt.items())), fn, params, strain, out=out)
            curves = exe(params, strain)
        else:
            base = np.asarray(jax.random.split(jax.random.PRNGKey(spec["seed"]), spec["seeds"]))
            keys = jnp.asarray(base[[s for _, _, s, _ in members]])
            fn = _batched(model, spec, n_dev)
            static = (spec["method"], spec["streamlines"], tuple(sorted(spec["options"].items())), n_dev)
            if device is not None:  # committed to that device, so the executable is compiled for it
                dev = jax.local_devices()[device]
                params, keys, strain = jax.device_put((params, keys, jnp.asarray(strain)), dev)
                static = static + (("device", device),)
            exe, comp = compiled("sweep-" + model.name, static, fn, params, keys, strain,
                                 out=out if n_dev == 1 else None,
                                 compiler_options=model.compiler_options(spec["method"]))
            curves = exe(params, keys, strain)
        curves = jax.tree_util.tree_map(np.asarray, jax.block_until_ready(curves))
        steady = [model.steady(q) for q in ps[:n_real]] if homogeneous and model.steady else None
    wall = time.perf_counter() - t0
    rec = _records(model, spec, members[:n_real], curves, t_real, wall, comp, steady)
    if model.recorded_options:  # what this process ran, as the runs themselves resolve it
        ran = model.resolve(ps[0], spec["method"], dict(spec["options"]))
        rec.update({f"ran_{k}": np.full(n_real, str(ran[k])) for k in model.recorded_options if k in ran})
    return rec


def _records(model, spec, members, curves, t_real, wall, comp, steady=None):
    """Per-member observables (numpy, on the member's own window) and status; ``steady``
    (one float a member): the exact long-time stresses of deterministic curves."""
    from ..results import Status, window_status

    n = len(members)
    rec = {k: np.empty(n) for k in OBSERVABLES}
    status = np.asarray(curves.status[:n], np.int32).copy()
    t_max = max(t_real[:n])
    if spec.get("curves"):
        rec["strain"] = np.full((n, t_max), np.nan)
        rec["stress"] = np.full((n, t_max), np.nan)
        rec["banding"] = np.full((n, t_max), np.nan)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        for i in range(n):
            t = t_real[i]
            strain, stress, band = curves.strain[i, :t], curves.stress[i, :t], curves.banding[i, :t]
            o = obs.summarize(strain, stress, band, model.tail, None if steady is None else steady[i])
            for k in OBSERVABLES:
                rec[k][i] = float(o[k])
            if status[i] == Status.OK and not all(np.isfinite(rec[k][i]) for k in OBSERVABLES):
                status[i] = Status.NONFINITE
            status[i] = window_status(status[i:i + 1], strain, stress[None], model.tail)[0]
            if spec.get("curves"):
                rec["strain"][i, :t], rec["stress"][i, :t], rec["banding"][i, :t] = strain, stress, band
    g, a, s, sm = (np.array(c) for c in zip(*members))
    rec.update(gdot=g.astype(float), annealing=a.astype(float), seed=s.astype(np.int64),
               strain_max=sm.astype(float), status=status, n_steps=np.asarray(curves.n_steps[:n], np.int64),
               key=np.array([_key(x, y, z) for x, y, z, _ in members]),
               wall_s=np.full(n, wall / n), compile_s=np.full(n, comp / n))
    return rec
