"""jaxyield.compare: the ensemble statistics the benchmarks and tests share, against
closed forms and sampling distributions (fixed keys)."""

import numpy as np
import pytest

from jaxyield import compare


def test_seed_stats_and_single_seed():
    x = np.array([[1.0, 2.0], [3.0, 6.0]])
    mean, sd, se = compare.seed_stats(x)
    np.testing.assert_allclose(mean, [2.0, 4.0])
    np.testing.assert_allclose(sd, [np.sqrt(2.0), np.sqrt(8.0)])
    np.testing.assert_allclose(se, sd / np.sqrt(2.0))
    assert np.all(compare.seed_std(x[:1]) == 0.0)


def test_z_score_is_standard_normal_for_equal_means():
    """Equal means: z of two 50-seed samples is |N(0, 1)|; over 4000 columns its mean is
    sqrt(2/pi) (standard error 0.6/sqrt(4000) ~ 0.01) and a shifted mean is detected."""
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(50, 4000)), rng.normal(size=(50, 4000))
    z = compare.z_score(a, b)
    assert abs(z.mean() - np.sqrt(2 / np.pi)) < 0.04
    shifted = compare.z_score(a, b + 1.0)
    assert np.median(shifted) > 4.0  # 1 / sqrt(2/50) = 5
    # the floor enters in quadrature
    assert compare.z_score(a[:, :1], b[:, :1] + 1.0, floor=1e6)[0] < 1e-5


def test_smoothed_std_closed_forms():
    s = np.full(11, 0.5)
    np.testing.assert_allclose(compare.smoothed_std(s, 3), s)
    s = np.zeros(11)
    s[5] = 1.0
    out = compare.smoothed_std(s, 2)
    np.testing.assert_allclose(out[3:8], np.sqrt(1 / 5))  # windows of 5 holding the spike
    assert out[0] == 0.0 and out[10] == 0.0


def test_drop_strain_and_curve_errors():
    g = np.linspace(0.0, 10.0, 1001)
    stress = np.stack([np.tanh(-(g - c)) for c in (3.0, 6.5)])
    np.testing.assert_allclose(compare.drop_strain(g, stress), [3.0, 6.5], atol=0.0051)  # an interval either side
    rms, mx, at = compare.curve_errors(stress[0] + 0.1 * (g == g[400]), stress[0], np.full(g.size, 0.1), g)
    assert mx == pytest.approx(1.0) and at == g[400] and rms == pytest.approx(np.sqrt(1 / g.size))
