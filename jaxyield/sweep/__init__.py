"""Phase diagrams: one call over (gdot values) x (annealing values) x (seeds), any model.

    ds = jaxyield.phase_diagram("fluidity", gdot=[1e-3, 1e-2], tw=[1e4, 1e8], seeds=4,
                                streamlines=100, store="out/pd")
    ds.S_max.mean("seed").plot()          # failed seeds are NaN: never averaged in

How it runs.  The (point, seed) members are flattened, ordered by a predicted cost (the
model's ``cost``: the strain window, for SGR ageing scaled by the thermal hops slow shear
brings) and cut into chunks of one fixed size, set
by a memory budget, so that every chunk reuses one compiled kernel.  A chunk is one
``jit`` of the model's kernel ``vmap``ped over its members.  With several local devices,
lockstep models (the fluidity solver) ``shard_map`` a chunk over a 1-D mesh of them;
member i of a chunk goes to device i mod D, so the devices get members of similar cost
and wait only for members like themselves.  Models whose members run one after another
whatever the batch (the EPM and SGR fast steppers) instead cut chunks of one device's
share, and each device (one thread each) takes the next chunk as soon as it is free, so
no device waits for a slower member on another.  With a ``dask.distributed`` client the
chunks become Dask tasks on its workers; without one everything runs in this process.

The store (``store=DIR``): ``DIR/manifest.json`` (model, every parameter and setting,
code version), created in one step, and ``DIR/chunks/*.npz``, one file per finished chunk
(observables per member, optionally curves), each written atomically (a temp file, then
a rename), in the calling process as chunks finish, and named and tagged by a digest of
the settings.  Plain numpy and JSON (no pickle: opening a store runs no code);
:func:`load` assembles it into an ``xarray.Dataset``.  A rerun with the same settings
skips the members already in the store (members are named by their gdot, annealing value
and seed index, so a rerun may also add points); other settings are refused, also when
two runs start on one new folder at once.  A kill loses at most the chunks in flight; an
unreadable chunk is skipped with a :class:`StoreWarning` and recomputed by a resume.

We keep chunk files rather than zarr: zarr would be one more dependency, a region write
into one shared array is not atomic against a kill, and member-keyed files let a rerun
with another chunk size or an extended grid reuse what is there.
"""

from .analysis import crossover, fit_crossover
from .assemble import load
from .chunks import run_chunk
from .execute import chunk_size_for, phase_diagram
from .plan import FORMAT, MAX_POINTS, OBSERVABLES, Plan, default_memory_budget, make_plan, parse_values
from .store import StoreWarning, SweepStore

__all__ = ["phase_diagram", "load", "parse_values", "run_chunk", "SweepStore", "StoreWarning", "crossover",
           "fit_crossover", "chunk_size_for", "FORMAT", "MAX_POINTS", "OBSERVABLES", "Plan",
           "default_memory_budget", "make_plan"]
