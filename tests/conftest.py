import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import jaxyield  # noqa: E402,F401  (switches on float64 before any test builds arrays)
