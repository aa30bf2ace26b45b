import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jax  # noqa: E402

# The kernels need float64 and refuse without it; the high-level API scopes it itself
# (tests/test_x64_scope.py checks that setting in a fresh process).
jax.config.update("jax_enable_x64", True)

import tempfile  # noqa: E402

# the CLI's persistent compilation cache goes to a fresh folder, not the user's
os.environ.setdefault("JAXYIELD_CACHE_DIR", tempfile.mkdtemp(prefix="jaxyield-cache-"))
