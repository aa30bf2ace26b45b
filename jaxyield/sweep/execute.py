"""Running a sweep: :func:`phase_diagram`, its members cut into chunks of similar cost, on
this process's devices or on Dask workers, with progress and the store written as chunks
finish."""

from __future__ import annotations

import sys
import time

import numpy as np

from .. import _validate as V
from .assemble import _dataset
from .chunks import _devices, run_chunk
from .plan import _fmt, _key, default_memory_budget, make_plan
from .store import SweepStore, _merge


def _chunks(order, size):
    return [order[i:i + size] for i in range(0, len(order), size)]


def _progress_bar(total, enabled, desc):
    if enabled is None:
        enabled = _interactive()
    if not enabled:
        return None
    try:
        import ipywidgets  # noqa: F401

        from tqdm.auto import tqdm
    except ImportError:
        from tqdm import tqdm
    return tqdm(total=total, unit="point", desc=desc, file=sys.stderr, smoothing=0.1,
                bar_format="{l_bar}{bar}| {n:.1f}/{total} points [{elapsed}<{remaining}, {rate_fmt}]{postfix}")


def _interactive():
    if "ipykernel" in sys.modules:
        return True
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):
        return False


def _address(client):
    try:
        return str(client.scheduler.address)
    except AttributeError:  # pragma: no cover - another client layout
        return "dask"


def _client(client, workers):
    """(client, owned cluster or None) from a Client, a scheduler address, or a worker count."""
    if client is None and workers is None:
        return None, None
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:  # pragma: no cover - the optional extra
        raise ValueError("client/workers need dask[distributed]: pip install 'jaxyield[dask]'") from None
    if client is not None and workers is not None:
        raise ValueError("give either client (a scheduler) or workers (a local cluster), not both")
    if isinstance(client, str):
        return Client(client, set_as_default=False), None
    if client is not None:
        return client, None
    workers = V.integer("workers", workers, lo=1, hi=1024)
    cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=40)
    return Client(cluster, set_as_default=False), cluster


def phase_diagram(model, gdot, *, seeds=1, seed=0, method=None, streamlines=None, strain_max=None,
                  dstrain=None, store=None, memory_budget=None, chunk_size=None, client=None,
                  workers=None, devices=None, progress=None, order="cost", curves=False,
                  banded=True, pairs=None, **kw):
    """Run ``model`` over every (gdot, annealing value, seed) and return an ``xarray.Dataset``.

    gdot: imposed mean shear rates [1/tau0] (a list, or a string "a:b:n" of n log-spaced
    values or "v1,v2,..."); the annealing values, given the same way, are passed by the
    model's name for them (``tw=[...]`` for the fluidity model, ``ltilde=[...]`` for the
    EPM); seeds: realisations per point (seed index k uses the k-th of
    ``jax.random.split(PRNGKey(seed), seeds)``, as :func:`jaxyield.run` does, so a point
    here equals ``run(model, g, a, seeds=seeds, seed=seed)``); other keywords: the model's
    physical parameters (``eta``, ``l0``, ...) and solver options, shared by every point.
    strain_max: one window for all points (default: the model's per point).

    store: a folder to keep results in as chunks finish (resumable, see module doc).
    memory_budget [bytes] (default half the available memory) and chunk_size (members a
    chunk, rounded up to a multiple of the devices) set the chunks; devices: how many
    local devices to use (default all); client: a ``dask.distributed.Client`` or scheduler
    address, or workers=K for a local cluster of K processes; progress: a tqdm bar
    (default: on in a terminal or Jupyter); order: "cost" (group members of similar
    predicted cost) or "grid" (as given); curves: keep every curve in the Dataset;
    banded=False: the homogeneous curves only (deterministic, cheap: e.g. a finer grid for
    the overshoot contours); pairs: run only these (gdot, annealing value) cells of the
    grid, all in the same chunks (e.g. a panel whose annealing changes with gdot); the
    others stay "not run" (status -1, NaN).

    Dataset: dims (gdot, <annealing>, seed); the observables, ``status`` and ``n_steps``
    per member (observables NaN where status is not OK), ``n_failed`` per point, the
    homogeneous curve's observables per point (``overshoot_hom`` ...), parameters,
    settings and code version in ``attrs`` (with ``wall_s`` and ``compile_s``: seconds,
    the second the tracing and compiling inside the first)."""
    from .._runtime import x64

    with x64():
        plan = make_plan(model, gdot, seeds=seeds, seed=seed, method=method, streamlines=streamlines,
                         strain_max=strain_max, dstrain=dstrain, curves=curves, **kw)
    V.choice("order", order, ("cost", "grid"))
    budget = default_memory_budget() if memory_budget is None else V.number("memory_budget", memory_budget, lo=0, lo_open=True)
    if chunk_size is not None:
        chunk_size = V.integer("chunk_size", chunk_size, lo=1)
    if devices is not None:
        devices = V.integer("devices", devices, lo=1, hi=len(_devices()))
    cells = _cells(plan, pairs)
    st = SweepStore(store, plan.settings) if store is not None else None
    cl, cluster = _client(client, workers)
    t0 = time.perf_counter()
    try:
        counts = _execute(plan, st, budget, chunk_size, cl, devices, progress, order, bool(banded), cells)
    finally:
        if cluster is not None:
            cl.close()
            cluster.close()
    ds = _dataset(plan, counts.pop("records"), counts.pop("hom_records"), st)
    ds.attrs.update(wall_s=time.perf_counter() - t0, **counts)
    return ds


def _run_on_devices(specs, n_dev, finished):
    """Run the chunks ``specs`` one a local device, in order, each device taking the next
    as soon as it is free (one thread a device; XLA releases the GIL while it computes);
    finished(records) is called in this thread as chunks complete.  Ctrl-C: no new chunk
    starts, those running finish and are passed to ``finished``, then KeyboardInterrupt
    (a second Ctrl-C stops at once).  An error in a chunk stops the others the same way
    and is raised."""
    import queue
    import threading

    todo, done = queue.SimpleQueue(), queue.SimpleQueue()
    for spec in specs:
        todo.put(spec)
    stop = threading.Event()

    def worker(d):
        try:
            while not stop.is_set():
                try:
                    spec = todo.get_nowait()
                except queue.Empty:
                    return
                try:
                    done.put((None, run_chunk(dict(spec, device=d))))
                except BaseException as e:  # handed to the calling thread
                    done.put((e, None))
                    return
        finally:
            done.put(None)  # this device is done

    threads = [threading.Thread(target=worker, args=(d,), daemon=True, name=f"jaxyield-device-{d}")
               for d in range(n_dev)]
    for t in threads:
        t.start()
    error, left = None, n_dev

    def drain(block):
        nonlocal error, left
        while left:
            try:  # a timeout, so that Ctrl-C is seen
                msg = done.get(timeout=0.2) if block else done.get_nowait()
            except queue.Empty:
                if block:
                    continue
                return
            if msg is None:
                left -= 1
            elif msg[0] is not None:
                stop.set()
                error = error or msg[0]
            else:
                finished(msg[1])

    try:
        drain(block=True)
    except KeyboardInterrupt as e:
        stop.set()
        print("Ctrl-C: stopping after the chunks running now (press again to stop now)", file=sys.stderr, flush=True)
        for t in threads:
            t.join()
        drain(block=False)
        raise e
    finally:
        stop.set()  # whatever went wrong here: no new chunks
    if error is not None:
        raise error


def _spec(plan, kind, members, size, n_dev):
    import jax

    return dict(model=plan.model.name, kind=kind, method=plan.method, streamlines=plan.streamlines,
                options=plan.options, physical=plan.physical, dstrain=plan.dstrain, capacity=plan.capacity,
                seed=plan.seed, seeds=plan.seeds, curves=plan.curves, size=size, devices=n_dev,
                members=[(float(g), float(a), int(s), float(sm)) for g, a, s, sm in members],
                cache_dir=jax.config.jax_compilation_cache_dir or None)


def chunk_size_for(plan, budget, n_dev, chunk_size=None):
    """Members a chunk: ``chunk_size``, else as many as the memory budget allows (state
    paid once per device included), at most a point's seeds a device for lockstep models
    (similar members share a lockstep batch) and one a device otherwise; a multiple of
    the devices."""
    per, fixed = plan.model.member_bytes(plan.method, plan.streamlines, plan.options, plan.capacity)
    fit = int((budget - n_dev * fixed) // max(per, 1))
    if fit < 1:
        raise ValueError(f"memory_budget {budget:.3g} bytes is too small for one run of this size "
                         f"(needs {per + fixed:.3g} bytes)")
    if chunk_size is None:
        chunk_size = n_dev * (plan.seeds if plan.model.lockstep(plan.method) else 1)
    size = min(chunk_size, fit)
    return max(n_dev, (size // n_dev) * n_dev) if fit >= n_dev else size


def _cells(plan, pairs):
    """The (i, j) grid cells to run: all, or those of ``pairs`` (ValueError for a pair that
    is not a cell of the grid)."""
    every = [(i, j) for i in range(plan.gdot.size) for j in range(plan.values.size)]
    if pairs is None:
        return every
    gi = {_fmt(g): i for i, g in enumerate(plan.gdot)}
    ai = {_fmt(a): j for j, a in enumerate(plan.values)}
    try:
        pairs = [(float(g), float(a)) for g, a in pairs]
    except (TypeError, ValueError):
        raise ValueError(f"pairs must be (gdot, {plan.annealing}) number pairs") from None
    out = []
    for g, a in pairs:
        i, j = gi.get(_fmt(g)), ai.get(_fmt(a))
        if i is None or j is None:
            raise ValueError(f"pairs: ({g:g}, {a:g}) is not a cell of the grid (gdot and {plan.annealing} "
                             "must list both values)")
        if (i, j) not in out:
            out.append((i, j))
    if not out:
        raise ValueError("pairs must hold at least one (gdot, annealing) pair")
    return sorted(out)


def _execute(plan, st, budget, chunk_size, client, devices, progress, order, banded, points):
    """Run what the store lacks of the grid cells ``points`` (:func:`_cells`); returns
    counts and all records."""
    gl, al = plan.gdot, plan.values
    n_dev = devices or len(_devices())
    size = chunk_size_for(plan, budget, n_dev, chunk_size)  # refuses a budget too small, first
    # homogeneous curves first: deterministic, cheap, one call
    have_h = st.records("homogeneous", set_aside=True) if st is not None else {}
    done_h = set(have_h.get("key", []))
    todo_h = [(gl[i], al[j], 0, plan.strain_max[i, j]) for i, j in points
              if _key(gl[i], al[j], 0) not in done_h]
    if todo_h:
        # padded to a power of two: a resumed or extended sweep reuses the compiled solve
        size_h = 1 << (len(todo_h) - 1).bit_length()
        rec = run_chunk(_spec(plan, "homogeneous", todo_h, size_h, 1))
        if st is not None:
            st.save("homogeneous", rec)
        have_h = _merge([have_h, rec]) if have_h else rec

    have = st.records("banded", set_aside=True) if st is not None else {}
    done = set(have.get("key", []))
    todo = []
    for i, j in points:
        g, a = gl[i], al[j]
        cost = plan.model.cost(plan.params[i][j], plan.strain_max[i, j])
        for s in range(plan.seeds if banded else 0):
            if _key(g, a, s) not in done:
                todo.append((cost, (g, a, s, plan.strain_max[i, j])))
    if order == "cost":  # most expensive first, so the cheap tail fills idle workers
        todo.sort(key=lambda c: -c[0])
    # several local devices and runs that do not go in lockstep: chunks of one device's
    # share, each device taking the next as soon as it is free (shard_mapped chunks would
    # make each device wait for the slowest member of its chunk on the others)
    pool = client is None and n_dev > 1 and not plan.model.lockstep(plan.method)
    per = max(1, size // n_dev) if pool else size
    chunks = _chunks([m for _, m in todo], per)
    specs = [_spec(plan, "banded", c, per, 1 if pool else n_dev) for c in chunks]
    n_points = len(points)
    bar = _progress_bar(n_points, progress if banded else False, f"{plan.model.name} phase diagram")
    if bar is not None:
        bar.update((plan.seeds * n_points - len(todo)) / plan.seeds)
    new = []

    def finished(rec):
        if st is not None:
            st.save("banded", rec)
        new.append(rec)
        if bar is not None:
            bar.update(len(rec["key"]) / plan.seeds)

    from ..checkpoint import deferred_interrupt

    try:
        if pool:
            _run_on_devices(specs, n_dev, finished)
        elif client is None:
            for spec in specs:
                with deferred_interrupt(None):  # Ctrl-C: this chunk is finished and saved first
                    finished(run_chunk(spec))
        else:
            from dask.distributed import as_completed

            futures = client.map(run_chunk, specs, pure=False)
            for fut in as_completed(futures, loop=client.loop):
                finished(fut.result())
    finally:
        if bar is not None:
            bar.close()
    records = _merge(([have] if have else []) + new)
    compile_s = float(sum(np.sum(r["compile_s"]) for r in new) + (np.sum(rec["compile_s"]) if todo_h else 0.0))
    return dict(records=records, compile_s=compile_s, hom_records=have_h, n_computed=int(len(todo)), n_reused=int(plan.seeds * n_points * banded - len(todo)),
                n_chunks=len(specs), chunk_size=size, devices=n_dev,
                scheduler="in-process" if client is None else _address(client))
