"""SGR's trap-depth laws: each protocol's law of E at the start of shear (equilibrium,
ageing and cooling by the exact-in-step master equation), its seeded sampling, and the yield
laws the ensemble core steps (athermal :class:`TrapLaw`, thermal :class:`ThermalTrapLaw`)."""

from __future__ import annotations


import equinox as eqx
import jax
import jax.numpy as jnp

from .._ensemble import YieldLaw
from .params import N_CELLS, N_TIMES, SGRParams, TAIL


class ExponentialTraps(eqx.Module):
    """E ~ Exp(rate): rho (rate 1/x_g) and equilibrium at x0 (rate 1/x_g - 1/x0)."""

    rate: jax.Array

    def sample(self, key, shape):
        return jax.random.exponential(key, shape, dtype=jnp.float64) / self.rate

    def mean(self):
        return 1.0 / self.rate

    def cells(self, n=N_CELLS):
        """(edges, masses) of the law on n cells up to TAIL mean depths."""
        edges = trap_edges(TAIL / self.rate, n)
        mass = exponential_masses(edges, self.rate)
        return edges, mass / jnp.sum(mass)


class TabulatedTraps(eqx.Module):
    """A law of E given by its cell edges (n+1,) and cell masses (n,) (sum 1); sampled by
    inverse transform, uniform within a cell."""

    edges: jax.Array
    mass: jax.Array

    def sample(self, key, shape):
        cdf = jnp.concatenate([jnp.zeros(1), jnp.cumsum(self.mass)])
        u = jax.random.uniform(key, shape, dtype=jnp.float64) * cdf[-1]
        return jnp.interp(u, cdf, self.edges)

    def mean(self):
        return jnp.sum(self.mass * 0.5 * (self.edges[1:] + self.edges[:-1])) / jnp.sum(self.mass)

    def cells(self, n=None):
        return self.edges, self.mass / jnp.sum(self.mass)


def trap_edges(e_max, n=N_CELLS):
    """Cell edges 0 ... e_max, quadratic in the index: fine near E = 0, where thresholds
    sqrt(2E) and the rates e^{-E/x} change fastest."""
    return e_max * (jnp.arange(n + 1, dtype=jnp.float64) / n) ** 2


def exponential_masses(edges, rate):
    """Masses of Exp(rate) in the cells (the tail beyond the last edge dropped)."""
    return jnp.exp(-rate * edges[:-1]) * -jnp.expm1(-rate * (edges[1:] - edges[:-1]))


def _phi(z):
    """(1 - e^{-z}) / z, and 1 at z = 0."""
    zs = jnp.where(z > 1e-12, z, 1.0)
    return jnp.where(z > 1e-12, -jnp.expm1(-zs) / zs, 1.0 - 0.5 * z)


def relax_traps(mass, edges, dts, xs, tau0=1.0, xg=1.0):
    """Evolve cell masses of E under hops at l = 0, dP/dt = -r P + rho Y, through steps of
    length dts (K,) [tau0] at temperatures xs (K,): r = e^{-E/x}/tau0 at each cell's
    midpoint; over a step Y is constant and the rest exact, Y from conservation of mass."""
    mid = 0.5 * (edges[1:] + edges[:-1])
    rho = exponential_masses(edges, 1.0 / xg)

    def step(P, dx):
        dt, x = dx
        r = jnp.exp(-mid / jnp.maximum(x, 1e-300)) / tau0
        z = r * dt
        lost = jnp.sum(P * -jnp.expm1(-z))          # mass that hops out in the step
        gain = rho * dt * _phi(z)                    # rho (1 - e^{-r dt}) / r
        sg = jnp.sum(gain)
        Y = jnp.where(sg > 0, lost / jnp.where(sg > 0, sg, 1.0), 0.0)
        return P * jnp.exp(-z) + Y * gain, None

    P, _ = jax.lax.scan(step, mass, (dts, xs))
    return P


def age_times(tw, n=N_TIMES, first=1e-15):
    """Step lengths (n,) of a geometric time grid 0 < t_1 < ... < t_n = tw, t_1 = first*tw."""
    k = jnp.arange(n + 1, dtype=jnp.float64)
    t = tw * jnp.where(k == 0, 0.0, first ** (1.0 - (k - 1) / (n - 1)))
    return jnp.diff(t)


def trap_law(p: SGRParams, n_cells=N_CELLS, n_times=N_TIMES):
    """The one-element law of E at the start of shear after ``p.protocol``."""
    xg = p.xg
    if p.protocol == "quench":
        return ExponentialTraps(1.0 / xg - 1.0 / p.x0)
    if p.protocol == "cool":
        rate0 = 1.0 / xg - 1.0 / p.x0
        edges = trap_edges(TAIL / rate0, n_cells)
        t_cool = p.x0 / p.alpha
        dts = jnp.full((n_times,), 1.0) * (t_cool / n_times)
        xs = p.x0 - p.alpha * (jnp.arange(n_times) + 0.5) * (t_cool / n_times)
        return TabulatedTraps(edges, relax_traps(exponential_masses(edges, rate0), edges, dts, xs, p.tau0, xg))
    edges = trap_edges(TAIL * xg, n_cells)
    dts = age_times(p.tw, n_times)
    xs = jnp.full((n_times,), 1.0) * p.x
    return TabulatedTraps(edges, relax_traps(exponential_masses(edges, 1.0 / xg), edges, dts, xs, p.tau0, xg))


def seeded_depths(traps, delta, key, n, m):
    """Trap depths (n, m) float64 drawn from ``traps`` and seeded for banding,
    E (1 + delta sin 2 pi y) with y = (n + 1/2)/N."""
    E = traps.sample(key, (n, m))
    y = (jnp.arange(n) + 0.5) / n
    return E * (1.0 + delta * jnp.sin(2 * jnp.pi * y))[:, None]


class TrapLaw(YieldLaw):
    """SGR at x = 0 for the ensemble core: l = 0 at the start, E from the protocol's law
    (seeded as E (1 + delta sin 2 pi y)), threshold sqrt(2E/k) per element; a reborn
    element draws E from rho."""

    traps: eqx.Module
    delta: jax.Array
    k: float = eqx.field(static=True, default=1.0)
    xg: float = eqx.field(static=True, default=1.0)

    def start(self, key, n, m):
        E = seeded_depths(self.traps, self.delta, key, n, m)
        return jnp.zeros((n * m,), jnp.float32), jnp.sqrt(2.0 * E / self.k).astype(jnp.float32).ravel()

    def reborn(self, key, rows):
        E = self.xg * jax.random.exponential(key, rows.shape, dtype=jnp.float32)
        return jnp.sqrt(2.0 * E / self.k)

    @property
    def native_rebirth(self):
        return (self.k, self.xg)


class ThermalTrapLaw(YieldLaw):
    """SGR at temperature x >= 0 for the paper's stepper: l = 0 at the start, trap depths E
    from the protocol's law (seeded as E (1 + delta sin 2 pi y)) stored per element, every
    element yielding with probability r dt a step, r = min{1, exp(-(E - k l^2/2)/x)}/tau0
    (at x = 0: 1/tau0 where k l^2/2 > E); a reborn element draws E from rho."""

    traps: eqx.Module
    delta: jax.Array
    x: jax.Array
    tau0: jax.Array
    k: float = eqx.field(static=True, default=1.0)
    xg: float = eqx.field(static=True, default=1.0)
    thermal = True

    def start(self, key, n, m):
        E = seeded_depths(self.traps, self.delta, key, n, m)
        return jnp.zeros((n * m,), jnp.float32), E.astype(jnp.float32).ravel()

    def reborn(self, key, rows):
        return self.xg * jax.random.exponential(key, rows.shape, dtype=jnp.float32)

    def log_rate(self, l, E):
        """log(r tau0) = min{0, (k l^2/2 - E)/x} (float32), clamped at -80 (r tau0 < 2e-35
        counts as 0; at x = 0 this is the athermal rule: 0 above threshold, -80 below)."""
        x = jnp.maximum(self.x.astype(jnp.float32), 1e-30)
        return jnp.clip((0.5 * self.k * l * l - E) / x, -80.0, 0.0)

    def threshold(self, E):
        """|l| where the rate reaches 1/tau0: sqrt(2E/k)."""
        return jnp.sqrt(2.0 * jnp.maximum(E, 0.0) / self.k)

    def hazard(self, l, E, dt):
        x = self.x.astype(jnp.float32)
        excess = 0.5 * self.k * l * l - E                     # k l^2/2 - E
        xs = jnp.where(x > 0, x, 1.0)
        r = jnp.where(x > 0, jnp.exp(jnp.minimum(excess / xs, 0.0)), (excess > 0).astype(jnp.float32))
        pr = jnp.minimum(r * (dt / self.tau0).astype(jnp.float32), 1.0 - 1e-7)
        return (-jnp.log1p(-pr)).astype(jnp.float64)  # float32 is enough per step; the clock is float64


def sgr_law(p: SGRParams):
    """The ensemble core's law for ``p``: ageing (thermal; any x >= 0) or the athermal
    protocols (per-element thresholds sqrt(2E/k))."""
    if p.protocol == "age":
        return ThermalTrapLaw(trap_law(p), p.delta, p.x, p.tau0, k=p.G, xg=p.xg)
    return TrapLaw(trap_law(p), p.delta, k=p.G, xg=p.xg)
