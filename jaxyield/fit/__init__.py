"""Gradient-based fits (optax) for any registered model that describes them:

- :func:`fit_overshoot`: the annealing parameter that gives a target homogeneous stress
  peak or overshoot at each of a row of shear rates (the entry's
  :class:`jaxyield.OvershootFit`);
- :func:`fit_curve`: model parameters fitted to a measured stress-strain curve, with
  uncertainties from the Hessian of the loss (the entry's :class:`jaxyield.CurveFitSpec`);
- :func:`fit_curves`: several curves at once, material parameters shared and each curve's
  annealing its own;
- :func:`fit_posterior`: their posterior, sampled by NUTS (BlackJAX, an optional extra).

Gradients are forward mode through the solve, handed to reverse mode by
:func:`forward_grad`.  The fluidity model's differentiable peak is
:func:`jaxyield.entries.fluidity.fluidity_peak`.
"""

from ..io import CurveData, check_curve, read_curve
from ._optim import forward_grad, lbfgs, peak_quantity
from .curve import CurveFit, fit_curve
from .curves import CurvesFit, fit_curves
from .overshoot import PEAK_QUANTITIES, FitResult, fit_models, fit_overshoot
from .posterior import CurvePosterior, fit_posterior

__all__ = ["CurveData", "CurveFit", "CurvesFit", "fit_curves", "CurvePosterior", "fit_posterior", "FitResult", "PEAK_QUANTITIES", "check_curve", "fit_curve", "fit_models", "fit_overshoot",
           "forward_grad", "lbfgs", "peak_quantity", "read_curve"]
