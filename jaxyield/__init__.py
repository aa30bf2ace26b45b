"""jaxyield: ductile and brittle yielding of amorphous materials, on JAX.

float64 is switched on at import: the fluidity model's tau spans 1 ... 1e12.

XLA's CPU copy insertion is told to use region analysis (unless XLA_FLAGS already says
otherwise): without it XLA copies whole element arrays on every iteration of the EPM fast
method's inner loops (measured 10x slower at 1.6M elements).  The flag is read when JAX
first starts its CPU backend, so import jaxyield before running anything in JAX.
"""

import os as _os

_FLAG = "--xla_cpu_copy_insertion_use_region_analysis"
if _FLAG not in _os.environ.get("XLA_FLAGS", ""):
    _os.environ["XLA_FLAGS"] = (_os.environ.get("XLA_FLAGS", "") + f" {_FLAG}=true").strip()

import jax as _jax  # noqa: E402

_jax.config.update("jax_enable_x64", True)

from . import observables  # noqa: E402
from ._epm_master import master_equation_curve  # noqa: E402
from .epm import EPMParams, EPMResult, EPMRun, epm_params, run_epm, solve_epm  # noqa: E402
from .fluidity import (  # noqa: E402
    FluidityParams,
    FluidityResult,
    FluidityRun,
    default_strain_max,
    fluidity_params,
    homogeneous_exact,
    homogeneous_tau_exact,
    run_fluidity,
    solve_banded,
    solve_homogeneous,
    steady_stress_exact,
    strain_grid,
)

__all__ = [
    "EPMParams", "EPMResult", "EPMRun", "epm_params", "master_equation_curve", "run_epm", "solve_epm",
    "FluidityParams", "FluidityResult", "FluidityRun", "default_strain_max", "fluidity_params",
    "homogeneous_exact", "homogeneous_tau_exact", "observables", "run_fluidity", "solve_banded",
    "solve_homogeneous", "steady_stress_exact", "strain_grid",
]
