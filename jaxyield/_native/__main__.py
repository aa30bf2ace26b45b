"""``python -m jaxyield._native``: say whether the native kernels are installed and usable
here, and if not why (exit status 0 either way: without them the steppers use their
pure-XLA paths)."""

from . import available, build_info, why_unavailable

if __name__ == "__main__":
    info = build_info()
    if info is None:
        print(f"jaxyield: no native yield queues ({why_unavailable()}); the XLA queue runs")
    else:
        state = "in use" if available() else f"not used here: {why_unavailable()}"
        print(f"jaxyield: native yield queues {info['path']} (jaxlib {info['jaxlib']} headers; {state})")
