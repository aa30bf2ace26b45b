"""Soft glassy rheology (SGR, the seed's SI section 2) on the shared streamline ensemble.

Elements carry a trap depth E and a strain l; they yield at rate
r = tau0^-1 min{1, exp(-(E - k l^2/2)/x)} (k = G = 1), and a yield resets l = 0 and draws a
fresh E from rho(E) = exp(-E/x_g)/x_g (x_g = 1).  Streamlines, force balance and the
(-1, +2, -1) coupling are the EPM's (:mod:`jaxyield._ensemble`).  At x = 0 the rate is
1/tau0 where k l^2/2 > E, i.e. |l| > sqrt(2E/k): the EPM's rule with a threshold per
element, so athermal SGR runs through the ensemble core with a per-element
:class:`TrapLaw`.

Preparation protocols (each gives the state at the start of shear; l = 0 everywhere):

* ``age``: fresh (every E from rho) at t = -t_w, aged at temperature x for t_w, sheared at x;
* ``cool``: equilibrated at x0 (> 1), cooled linearly x(t) = x0 - alpha t to 0, sheared at 0;
* ``quench``: equilibrated at x0 (> 1), jumped to x = 0, sheared at 0.

Before shear l = 0 and elements are independent, so a protocol only sets the one-element
law of E.  Equilibrium at x0 is P_eq(E) ~ rho(E) e^{E/x0}, an exponential of rate
1/x_g - 1/x0 (sampled exactly).  Ageing and cooling evolve the master equation
dP/dt = -r(E) P + rho(E) Y(t), Y = int r P, on cells in E (:func:`relax_traps`): over each
time step Y is held constant and the rest is exact (P <- P e^{-r dt} + Y rho (1 - e^{-r dt})/r,
Y fixed by conservation of mass), which stays accurate for r dt >> 1 and on geometric time
grids, so ageing to t_w = 1e12 costs a fixed 2048 steps.  The law is then sampled by
inverse transform on its cells.

Seed of banding (after preparation): E -> E (1 + delta sin(2 pi y)), y = (n + 1/2)/N.
Banding measure: the std over y of gdot_n / gdot (``banding_std``).

Methods.  The athermal protocols (``cool``, ``quench``) run banded with both methods of the
ensemble core: per-element thresholds sqrt(2E/k) (:class:`TrapLaw`).  ``age`` (thermal,
any x >= 0, :class:`ThermalTrapLaw`) runs with our fast stepper (the default): hazards
integrated along each step's linear paths, an active set bounded by the hazard over a time
horizon, yields processed in time order (see jaxyield._ensemble_fast); or with the paper's
scheme, every element yielding with probability r Dt a step.  Against the renewal curve
both sit within about 0.1% (docs/models/sgr.md).
"""


from .params import (
    AGE_MARGIN, ANNEALING, CAPACITY, DSTRAIN, N_CELLS, N_TIMES, PAPER_DT, PROTOCOLS, PROTOCOL_PARAMS,
    SGRParams, TAIL, sgr_params,
)
from .laws import (
    ExponentialTraps, TabulatedTraps, ThermalTrapLaw, TrapLaw, age_times, exponential_masses, relax_traps,
    seeded_depths, sgr_law, trap_edges, trap_law,
)
from .renewal import (
    CohortState, cohort_curve, cohort_solver, homogeneous_curves, renewal_moments, steady_stress, steady_value,
)
from .model import (
    AGE_QUEUE, FAST_COMPILER_OPTIONS, FAST_DEFAULTS, HOMOGENEOUS_METHODS, AGE_FAST_DEFAULTS, PAST_PEAK,
    PAST_PEAK_AGE, check_sweep, default_strain_max, fast_config, member_bytes, reported,
    resolve_sweep_options, run_cost, run_sgr, runner, solve_sgr,
)

__all__ = [
    "AGE_MARGIN", "AGE_QUEUE", "ANNEALING", "CAPACITY", "CohortState", "DSTRAIN", "ExponentialTraps",
    "FAST_COMPILER_OPTIONS", "FAST_DEFAULTS", "HOMOGENEOUS_METHODS", "AGE_FAST_DEFAULTS", "N_CELLS", "N_TIMES",
    "PAPER_DT", "PAST_PEAK", "PAST_PEAK_AGE", "PROTOCOLS", "PROTOCOL_PARAMS", "SGRParams", "TAIL",
    "TabulatedTraps", "ThermalTrapLaw", "TrapLaw", "age_times", "check_sweep", "cohort_curve",
    "cohort_solver", "default_strain_max", "exponential_masses", "fast_config", "homogeneous_curves",
    "member_bytes", "relax_traps", "renewal_moments", "reported", "resolve_sweep_options", "run_cost",
    "run_sgr", "runner", "seeded_depths", "sgr_law", "sgr_params", "solve_sgr", "steady_stress",
    "steady_value", "trap_edges", "trap_law",
]
