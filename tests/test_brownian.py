"""The dyadic Brownian path: a deterministic function of t, with Brownian statistics."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxyield._brownian import MAX_DEPTH, DyadicBrownianPath

N_PATHS = 20000
T0, T1 = 2.0, 9.0
TIMES = np.array([2.0, 2.3, 3.234567, 5.5, 5.50001, 8.0, 9.0])


@pytest.fixture(scope="module")
def samples():
    """W at TIMES for N_PATHS independent keys, depth 30, float64."""
    with jax.enable_x64(True):
        def values(key):
            path = DyadicBrownianPath(T0, T1, key, depth=MAX_DEPTH)
            return jax.vmap(path.evaluate)(jnp.asarray(TIMES))

        keys = jax.random.split(jax.random.PRNGKey(11), N_PATHS)
        return np.asarray(jax.jit(jax.vmap(values))(keys))


def test_starts_at_zero_and_has_the_covariance_min_s_t(samples):
    s = TIMES - T0
    assert np.all(samples[:, 0] == 0.0)
    cov = samples[:, 1:].T @ samples[:, 1:] / N_PATHS  # E W(s) W(t), mean known to be 0
    expected = np.minimum.outer(s[1:], s[1:])
    # se of a sample second moment E[XY]: sqrt((E X^2 E Y^2 + (E XY)^2) / n)
    se = np.sqrt((np.outer(s[1:], s[1:]) + expected**2) / N_PATHS)
    assert np.all(np.abs(cov - expected) < 4.5 * se), (cov - expected) / se
    mean = samples[:, 1:].mean(axis=0)
    assert np.all(np.abs(mean) < 4.5 * np.sqrt(s[1:] / N_PATHS))


def test_increments_are_independent_with_variance_dt(samples):
    inc = np.diff(samples, axis=1)
    dt = np.diff(TIMES)
    keep = dt > 1e-3  # the 1e-5 interval is checked for its variance alone below
    var = (inc**2).mean(axis=0)
    assert np.all(np.abs(var / dt - 1.0) < 4.5 * np.sqrt(2.0 / N_PATHS))
    z = inc[:, keep] / np.sqrt(dt[keep])
    corr = z.T @ z / N_PATHS - np.eye(keep.sum())
    assert np.max(np.abs(corr)) < 4.5 / np.sqrt(N_PATHS)


def test_a_query_is_a_deterministic_function_of_t():
    with jax.enable_x64(True):
        path = DyadicBrownianPath(T0, T1, jax.random.PRNGKey(3), depth=MAX_DEPTH)
        a, b, c = 2.1, 2.1000003, 8.7
        ab, bc, ac = (float(path.evaluate(x, y)) for x, y in ((a, b), (b, c), (a, c)))
        assert abs(ab + bc - ac) < 1e-14 * abs(ac) + 1e-15
        # the same point through jit and outside it: the same value up to the order of the sum
        assert abs(float(jax.jit(lambda t: path.evaluate(t))(b)) - float(path.evaluate(b))) < 1e-12
        assert float(path.evaluate(T1)) == float(path.evaluate(T1 + 1.0))  # clipped to the end


def test_linear_inside_the_finest_interval():
    with jax.enable_x64(True):
        path = DyadicBrownianPath(0.0, 1.0, jax.random.PRNGKey(5), depth=3)
        w = [float(path.evaluate(t)) for t in (0.25, 0.3125, 0.375)]  # 0.25 .. 0.375 is one interval
        assert abs(w[1] - 0.5 * (w[0] + w[2])) < 1e-15


def test_refuses_a_depth_out_of_range():
    with pytest.raises(ValueError, match="depth must be in 1..30"):
        DyadicBrownianPath(0.0, 1.0, jax.random.PRNGKey(0), depth=31)
