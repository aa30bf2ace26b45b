"""SGR's parameters: the protocols, their annealing parameters and the validated
:class:`SGRParams`."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp

from .. import _validate as V
from .._runtime import as_f64 as _f64


PROTOCOLS = ("age", "cool", "quench")
ANNEALING = {"age": "tw", "cool": "alpha", "quench": "x0"}  # each protocol's annealing parameter
PROTOCOL_PARAMS = {"age": ("x", "tw"), "cool": ("alpha", "x0"), "quench": ("x0",)}
DSTRAIN = 0.005     # default save spacing in strain
CAPACITY = 2049     # default save-grid length (longer windows double it)
PAPER_DT = 0.05     # the paper's time step [tau0]
N_CELLS = 2048      # cells of the trap-depth law
N_TIMES = 2048      # time steps of ageing / cooling
TAIL = 40.0         # the E grid reaches TAIL mean depths: the mass beyond is e^-40
AGE_MARGIN = 12.0   # ageing: the grid reaches this far past the emptied depths (mass beyond ~6e-6)


class SGRParams(eqx.Module):
    """Parameters of one SGR run (array leaves; ``protocol`` static).

    gdot: mean shear rate [1/tau0]; x: noise temperature during shear (``age``; 0 for the
    athermal protocols); tw: ageing time [tau0] (``age``); alpha: cooling rate [1/tau0]
    (``cool``); x0: equilibration temperature (``cool``, ``quench``); eta: solvent
    viscosity [G tau0]; w: coupling strength; delta: seed amplitude of the trap depths;
    tau0: attempt time; static: protocol, G (= k, the modulus) and xg (the glass
    temperature, mean depth of rho)."""

    gdot: jax.Array = eqx.field(converter=_f64)
    x: jax.Array = eqx.field(converter=_f64, default=0.0)
    tw: jax.Array = eqx.field(converter=_f64, default=0.0)
    alpha: jax.Array = eqx.field(converter=_f64, default=1.0)
    x0: jax.Array = eqx.field(converter=_f64, default=5.0)
    eta: jax.Array = eqx.field(converter=_f64, default=0.05)
    w: jax.Array = eqx.field(converter=_f64, default=0.05)
    delta: jax.Array = eqx.field(converter=_f64, default=1e-3)
    tau0: jax.Array = eqx.field(converter=_f64, default=1.0)
    protocol: str = eqx.field(static=True, default="quench")
    G: float = eqx.field(static=True, converter=float, default=1.0)
    xg: float = eqx.field(static=True, converter=float, default=1.0)

    @property
    def annealing(self):
        """The value of this protocol's annealing parameter (tw, alpha or x0)."""
        return getattr(self, ANNEALING[self.protocol])


def sgr_params(gdot, annealing=None, *, protocol="quench", x=None, tw=None, alpha=None, x0=None,
               eta=0.05, w=0.05, delta=1e-3, tau0=1.0):
    """Validated :class:`SGRParams` (ValueError naming any bad argument).  ``annealing``
    is the protocol's own parameter (age: tw, cool: alpha, quench: x0), an alternative to
    naming it.  Defaults: age x = 0.3; cool x0 = 5.  Traced values pass through, checked
    when they run."""
    protocol = V.choice("protocol", protocol, PROTOCOLS)
    given = dict(x=x, tw=tw, alpha=alpha, x0=x0)
    own = ANNEALING[protocol]
    if annealing is not None:
        if given[own] is not None:
            raise ValueError(f"give {own} once (as annealing or as {own}=)")
        given[own] = annealing
    allowed = PROTOCOL_PARAMS[protocol]
    wrong = [k for k, v in given.items() if v is not None and k not in allowed]
    if wrong:
        raise ValueError(f"{', '.join(wrong)} does not apply to protocol {protocol} "
                         f"(its parameters: {', '.join(allowed)})")
    if given[own] is None:
        raise ValueError(f"protocol {protocol} needs {own}")
    kw = {}
    t0 = V.param("tau0", tau0, lo=0, lo_open=True)
    if protocol == "age":
        kw["x"] = V.param("x", 0.3 if x is None else x, lo=0, hi=1e3)
        kw["tw"] = V.param("tw", given["tw"], lo=0, hi=1e300)
        # ageing empties the traps shallower than E* = x ln(tw/tau0) and leaves e^-(E - E*)
        # beyond: the grid's last cell, at TAIL, must sit AGE_MARGIN past E* (mass beyond it
        # below e^-AGE_MARGIN), else deeper ageing would read the same law
        # (for x > 1 the law tends to equilibrium, whose own tail e^-E(1 - 1/x) fits when
        # 40 (1 - 1/x) >= AGE_MARGIN: no limit then)
        x = kw["x"]
        if V.traced(x) or V.traced(kw["tw"]) or V.traced(t0):
            deep = (0.0 < x) & (x < TAIL / (TAIL - AGE_MARGIN))
            depth = jnp.log(jnp.maximum(kw["tw"], 1e-300) / t0) * jnp.minimum(x, 1.0)
            kw["tw"] = eqx.error_if(jnp.asarray(kw["tw"], float), deep & (depth > TAIL - AGE_MARGIN),
                                    f"tw must be <= tau0 exp({TAIL - AGE_MARGIN:g} / x): older samples hold traps "
                                    f"deeper than the trap-depth grid (E <= {TAIL:g}) resolves")
        else:
            deep = 0.0 < x < TAIL / (TAIL - AGE_MARGIN)
            tw_max = t0 * math.exp(min((TAIL - AGE_MARGIN) / min(x, 1.0), 700.0)) if deep else math.inf
            if kw["tw"] > tw_max:
                raise ValueError(f"tw must be <= {tw_max:.3g} tau0 at x={kw['x']:g} (got {kw['tw']:g}): older "
                                 f"samples hold traps deeper than the trap-depth grid (E <= {TAIL:g}) resolves")
    else:
        x0 = 5.0 if given["x0"] is None else given["x0"]
        kw["x0"] = V.param("x0", x0, lo=1.0, lo_open=True, hi=1e6)
        if protocol == "cool":
            kw["alpha"] = V.param("alpha", given["alpha"], lo=0, lo_open=True, hi=1e6)
    return SGRParams(gdot=V.param("gdot", gdot, lo=0, lo_open=True), eta=V.param("eta", eta, lo=0, lo_open=True),
                     w=V.param("w", w, lo=0, hi=0.5), delta=V.param("delta", delta, lo=0, hi=0.5),
                     tau0=t0, protocol=protocol, **kw)
