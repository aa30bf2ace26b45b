"""``python -m jaxyield._native``: build the native kernels now (``make venv`` does), and say
where they are or why they cannot be built (exit status 0 either way: without them the
steppers use their pure-XLA paths)."""

import sys

from . import available, build, why_unavailable

if __name__ == "__main__":
    try:
        path = build()
    except RuntimeError as e:
        print(f"jaxyield: native thermal queue not built ({str(e).splitlines()[0]}); the XLA queue will be used",
              file=sys.stderr)
    else:
        ok = available()
        print(f"jaxyield: native thermal queue {path}" + ("" if ok else f" (unusable: {why_unavailable()})"))
