"""Linear stability of the homogeneous base state against shear banding (SI section 1), one
module an analysis: the fluidity model's autodiff Jacobians along its homogeneous run
(:mod:`.fluidity`), the athermal EPM's slow-shear analysis (:mod:`.epm`), the athermal
SGR's quasi-static one (:mod:`.sgr`) and SGR ageing's tangent of the cohort form
(:mod:`.sgr_ageing`).  Each model's registry entry names its analysis
(:class:`jaxyield.Analysis`)."""

from ._common import B_CAP
from .epm import EPMStability, epm_slow_curve, epm_slow_peak, epm_stability
from .fluidity import (DEFAULT_CELLS, FluidityStability, diffusive_cutoff, fluidity_mode_matrix, fluidity_si_omega,
                       fluidity_stability)
from .sgr import SGRStability, sgr_athermal_stability, sgr_stability
from .sgr_ageing import SGRAgeingStability, coupling_eigenvalues, sgr_ageing_stability

__all__ = ["B_CAP", "DEFAULT_CELLS", "FluidityStability", "fluidity_mode_matrix", "fluidity_si_omega",
           "fluidity_stability", "diffusive_cutoff", "EPMStability", "epm_slow_curve", "epm_slow_peak",
           "epm_stability", "SGRStability", "sgr_athermal_stability", "sgr_stability", "SGRAgeingStability",
           "coupling_eigenvalues", "sgr_ageing_stability"]
