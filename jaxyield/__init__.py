"""jaxyield: ductile and brittle yielding of amorphous materials, on JAX.

Importing jaxyield changes no JAX setting.  The high-level functions (``run``,
``run_fluidity``, ``run_epm``) and the CLI compute in float64 inside their own
``jax.enable_x64(True)`` scope; the kernels (``solve_*``) need float64 and refuse with a
ValueError when it is off (call them inside ``with jax.enable_x64(True):``).
"""

from ._version import __version__

from . import observables  # noqa: E402
from ._epm_master import master_equation_curve, steady_stress_renewal  # noqa: E402
from ._epm_meanfield import meanfield_curve  # noqa: E402
from ._runtime import count_compilations, default_cache_dir, enable_compilation_cache, use_host_devices  # noqa: E402
from .epm import (  # noqa: E402
    EPMParams,
    EPMState,
    epm_jit,
    epm_params,
    master_curves,
    run_epm,
    solve_epm,
)
from .fluidity import (  # noqa: E402
    FluidityParams,
    default_strain_max,
    fluidity_params,
    homogeneous_curves,
    homogeneous_exact,
    homogeneous_tau_exact,
    run_fluidity,
    solve_banded,
    solve_homogeneous,
    steady_stress_exact,
    strain_grid,
)
from .models import (  # noqa: E402
    Analysis,
    CurveFitSpec,
    Model,
    Option,
    OvershootFit,
    check_applies,
    get_model,
    model_names,
    register,
    run,
    unregister,
)
from .results import Curves, Run, Status  # noqa: E402
from . import sgr  # noqa: E402
from .sgr import SGRParams, run_sgr, sgr_params, solve_sgr  # noqa: E402
from .sweep import StoreWarning, crossover, fit_crossover, load, parse_values, phase_diagram  # noqa: E402
from . import fit, stability  # noqa: E402
from .fit import CurveData, fit_curve, fit_curves, fit_overshoot, fit_posterior, read_curve  # noqa: E402
from .stability import epm_stability, fluidity_stability, sgr_stability  # noqa: E402

from . import entries  # noqa: E402,F401  (registers the built-in models)

__all__ = [
    "Analysis", "CurveFitSpec", "Curves", "Model", "Option", "OvershootFit", "Run", "Status", "StoreWarning", "__version__", "check_applies", "count_compilations", "default_cache_dir",
    "crossover", "enable_compilation_cache", "fit_crossover", "get_model", "load", "parse_values", "phase_diagram", "model_names", "register", "run", "unregister",
    "EPMParams", "EPMState", "epm_jit", "epm_params", "master_curves",
    "master_equation_curve", "meanfield_curve", "run_epm", "solve_epm", "steady_stress_renewal",
    "FluidityParams", "default_strain_max", "fluidity_params",
    "homogeneous_curves", "homogeneous_exact", "homogeneous_tau_exact", "observables",
    "run_fluidity", "solve_banded", "use_host_devices", "solve_homogeneous", "steady_stress_exact", "strain_grid",
    "SGRParams", "run_sgr", "sgr", "sgr_params", "solve_sgr",
    "CurveData", "epm_stability", "fit", "fit_curve", "fit_curves", "fit_overshoot", "fit_posterior", "read_curve", "fluidity_stability", "sgr_stability", "stability",
]
