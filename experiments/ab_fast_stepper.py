"""A/B of the ensemble core's fast stepper: a committed revision against the working tree.

Both versions of the stepper (jaxyield/_ensemble_fast.py and its _fast_*.py modules) run in
one process, on the same SGR points and keys, alternating (old, new, then new, old, ...), so that the machine's drift falls on
both alike.  Prints per point the warm wall times, their ratio (old/new, medians) and
whether the two runs are bit-identical (stress and B curves, step and rebuild counts):
a change meant only to make the step cheaper must keep "same": true.

    python experiments/ab_fast_stepper.py [--against REV] [--protocol quench|cool|age]
        [--points G:A,G:A,...] [--elements M] [--repeats R] [--queues]

--queues (ageing): instead of a revision, the working tree's XLA thermal queue ("old")
against its native one ("new"); their random streams differ, so "same" is false and the
columns S_max / B_max show the two runs' values.

Defaults: --against HEAD, quench, points 0.1:10,1e-4:10,1e-2:1.25,1e-3:1.5 (gdot:annealing),
M = 80000 (N = 20), 2 repeats.  One core is enough (``taskset -c 0``); run two at once only
on points of similar cost.
"""

from __future__ import annotations

import argparse
import hashlib
import importlib.util
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np

ANNEALING = {"quench": "x0", "cool": "alpha", "age": "tw"}


STEPPER = re.compile(r"^jaxyield/(_ensemble_fast|_fast_\w+)\.py$")


def load_revision(rev):
    """The stepper as of git revision ``rev``: its modules (``jaxyield/_ensemble_fast.py``
    and the ``_fast_*.py`` it is split into) imported as one package under another name,
    their imports of each other kept within it and the rest of jaxyield the working tree's."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    git = lambda *a: subprocess.run(["git", "-C", root, *a], check=True, capture_output=True, text=True).stdout
    try:
        names = [m.group(1) for m in map(STEPPER.match, git("ls-tree", "--name-only", rev, "jaxyield/").split())
                 if m]
        sources = {name: git("show", f"{rev}:jaxyield/{name}.py") for name in names}
    except subprocess.CalledProcessError as e:
        print(f"ab_fast_stepper.py: cannot read revision {rev!r}: {e.stderr.strip()}", file=sys.stderr)
        sys.exit(2)
    folder = os.path.join(tempfile.mkdtemp(), "fast_old")
    os.makedirs(folder)
    own = "|".join(names)
    for name, src in sources.items():
        src = re.sub(rf"from \.({own}) import", r"from fast_old.\1 import", src)
        src = re.sub(r"from \.(\w*) import", r"from jaxyield.\1 import", src)
        src = src.replace("from jaxyield. import", "from jaxyield import")
        with open(os.path.join(folder, f"{name}.py"), "w") as fh:
            fh.write(src)
    with open(os.path.join(folder, "__init__.py"), "w") as fh:
        fh.write("")
    sys.path.insert(0, os.path.dirname(folder))
    return importlib.import_module("fast_old._ensemble_fast")


def parse_points(text):
    try:
        points = [tuple(float(v) for v in item.split(":")) for item in text.split(",")]
    except ValueError:
        points = []
    if not points or any(len(pt) != 2 for pt in points):
        print(f"ab_fast_stepper.py: --points wants gdot:annealing pairs separated by commas, got {text!r}",
              file=sys.stderr)
        sys.exit(2)
    return points


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", default="HEAD", help="git revision of the old stepper (default HEAD)")
    ap.add_argument("--protocol", default="quench", choices=("quench", "cool", "age"))
    ap.add_argument("--points", default="0.1:10,1e-4:10,1e-2:1.25,1e-3:1.5", help="gdot:annealing,...")
    ap.add_argument("--elements", type=int, default=80_000, help="M per streamline (N = 20)")
    ap.add_argument("--repeats", type=int, default=2, help="timed runs of each version per point")
    ap.add_argument("--queues", action="store_true", help="XLA (old) against native (new) thermal queue")
    args = ap.parse_args(argv)
    points = parse_points(args.points)
    if args.repeats < 1 or args.elements < 10:
        print("ab_fast_stepper.py: --repeats must be >= 1 and --elements >= 10", file=sys.stderr)
        sys.exit(2)

    import jax
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from jaxyield import _ensemble, _ensemble_fast, sgr
    from jaxyield._runtime import save_grid

    cfg = dict(sgr.FAST_DEFAULTS, h_max=10.0)
    m = args.elements
    if args.queues:
        if args.protocol != "age":
            print("ab_fast_stepper.py: --queues needs --protocol age", file=sys.stderr)
            sys.exit(2)
        versions = (("old", _ensemble_fast, dict(queue="xla")), ("new", _ensemble_fast, dict(queue="native")))
    else:
        versions = (("old", load_revision(args.against), {}), ("new", _ensemble_fast, {}))
    fns = {name: _ensemble.epm_jit(lambda p, law, key, strain, mod=mod, kw=kw: mod.solve(p, law, key, strain, 20, m, False,
                                                                                    **cfg, **kw))
           for name, mod, kw in versions}
    for g, a in points:
        try:
            p = sgr.sgr_params(g, a, protocol=args.protocol)
        except ValueError as e:
            print(f"ab_fast_stepper.py: {e}", file=sys.stderr)
            sys.exit(2)
        strain, _ = save_grid(sgr.default_strain_max(p), sgr.DSTRAIN, sgr.CAPACITY)
        law, strain = sgr.sgr_law(p), jnp.asarray(strain)
        for f in fns.values():  # compile and warm
            jax.block_until_ready(f(p, law, jax.random.PRNGKey(0), strain))
        walls, sig, peaks = {"old": [], "new": []}, {}, {}
        for r in range(args.repeats):
            for name in (("old", "new") if r % 2 == 0 else ("new", "old")):
                t0 = time.perf_counter()
                out = jax.block_until_ready(fns[name](p, law, jax.random.PRNGKey(1), strain))
                walls[name].append(time.perf_counter() - t0)
                digest = hashlib.md5(np.asarray(out[0]).tobytes() + np.asarray(out[1]).tobytes()).hexdigest()[:8]
                sig[name] = (digest, int(out[2]), int(out[3]))
                peaks[name] = (float(np.max(out[0])), float(np.max(out[1])))
        ratio = float(np.median(walls["old"]) / np.median(walls["new"]))
        print(f"{args.protocol} gdot={g:g} {ANNEALING[args.protocol]}={a:g}: "
              f"old {', '.join(f'{w:.2f}' for w in walls['old'])} s, new {', '.join(f'{w:.2f}' for w in walls['new'])} s, "
              f"old/new {ratio:.3f}, same: {sig['old'] == sig['new']} (steps {sig['new'][1]}, rebuilds {sig['new'][2]})"
              + ("" if sig["old"] == sig["new"] else
                 f"; max stress old/new {peaks['old'][0]:.4g}/{peaks['new'][0]:.4g}, max B^2 {peaks['old'][1]:.4g}/{peaks['new'][1]:.4g}"),
              flush=True)


if __name__ == "__main__":
    main()
