import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

# The kernels need float64 and refuse without it; the high-level API scopes it itself
# (tests/test_interface.py::test_import_sets_nothing_global_and_runs_scope_float64 checks
# that in a fresh process).
jax.config.update("jax_enable_x64", True)

import tempfile  # noqa: E402

# the CLI's persistent compilation cache goes to a fresh folder, not the user's
os.environ.setdefault("JAXYIELD_CACHE_DIR", tempfile.mkdtemp(prefix="jaxyield-cache-"))

# One persistent compilation cache for every process of the run: the controller sets the
# folder before xdist starts its workers, which inherit it, and so do the notebook kernels
# (JAX reads JAX_COMPILATION_CACHE_DIR at import).  A kernel compiled by one process is
# loaded by the others (measured: the suite's summed test time 1664 -> 1522 s).
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.environ["JAXYIELD_CACHE_DIR"])
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
