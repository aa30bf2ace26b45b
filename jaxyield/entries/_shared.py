"""What the built-in models' entries share: the default solvent viscosity, the settings of
the streamline-ensemble steppers (EPM and SGR), the ensemble flags of their stability
analyses, and figures drawn on demand."""

import importlib

from ..models import Option

ETA = 0.05  # default solvent viscosity [G tau0] of every built-in model

# the settings of the streamline-ensemble steppers (EPM and SGR)
PAPER = ("paper", "ensemble")
ENSEMBLE_STEPPER_OPTIONS = (
    Option("dt", "paper scheme's time step [tau0] (default 0.05; must be < 2 eta/G)", default=0.05, methods=PAPER),
    Option("h_max", "fast method's longest step [tau0] (default 10)", default=10.0, methods=("fast",)),
    Option("dl_max", "fast method's most strain of a streamline per step (default 0.01)", default=0.01,
           methods=("fast",)),
    Option("lag_max", "fast method's most stress-jump strain per step that the rates miss (default 0.0025; SGR ageing 1e-3)",
           methods=("fast",)),
    Option("predict", "fast method's weight of the last step in the predicted jump rate, 0 <= p < 1 (0: off; "
           "default 0.3)", default=0.3, methods=("fast",)),
    Option("chunk", "paper scheme's yields per inner iteration (default 512)", kind="int", default=512,
           methods=PAPER),
    Option("max_steps", "fast method's cap on steps (default 2000000)", kind="int", default=2_000_000,
           methods=("fast",)),
    Option("queue", "fast method's yield queue: auto (default: native where it can run, else xla), "
           "native (C++, on the CPU) or xla; same physics", kind="str", methods=("fast",)),
)


def ensemble_stability_options(own):
    """A stability analysis's flags: the model's own ``own``, then the ensemble's sizes, the
    banded runs' seeds, whether to run them and their time step."""
    return own + (
        Option("streamlines", "streamlines N (default 20)", kind="int"),
        Option("elements", "elements M (default 4000)", kind="int"),
        Option("seeds", "realisations of the banded runs (default 4)", kind="int"),
        Option("seed", "base random seed of the banded runs (default 0)", kind="int"),
        Option("banded", "also run the banded ensemble (paper scheme) to measure", kind="flag"),
        Option("dt", "time step of the banded runs (default 0.05)"))


def figure(name):
    """``jaxyield.plotting.<name>(result, path)``, imported when first drawn (matplotlib is
    not loaded until a figure is asked for)."""
    return lambda result, path: getattr(importlib.import_module("jaxyield.plotting"), name)(result, path)
