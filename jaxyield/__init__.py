"""jaxyield: ductile and brittle yielding of amorphous materials, on JAX.

float64 is switched on at import: the fluidity model's tau spans 1 ... 1e12.
"""

import jax as _jax

_jax.config.update("jax_enable_x64", True)

from . import observables  # noqa: E402
from ._epm_master import master_equation_curve  # noqa: E402
from .epm import EPMParams, EPMResult, EPMRun, epm_jit, epm_params, run_epm, solve_epm  # noqa: E402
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
    "EPMParams", "EPMResult", "EPMRun", "epm_jit", "epm_params", "master_equation_curve", "run_epm", "solve_epm",
    "FluidityParams", "FluidityResult", "FluidityRun", "default_strain_max", "fluidity_params",
    "homogeneous_exact", "homogeneous_tau_exact", "observables", "run_fluidity", "solve_banded",
    "solve_homogeneous", "steady_stress_exact", "strain_grid",
]
