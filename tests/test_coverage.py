"""SPEC §7's judgement of error bars (``piezojax.identify.coverage``): its bands against SciPy's
exact distributions, and the verdict on synthetic errors whose true σ is known: calibrated bars
pass, bars half or twice too wide fail."""

import numpy as np
import pytest
from scipy import stats

from piezojax.identify import coverage


@pytest.mark.parametrize("n", [50, 400, 800, 1600])
def test_binomial_band_is_scipys(n):
    lo, hi = coverage.binomial_band(n)
    assert (lo, hi) == tuple(int(q) for q in stats.binom.ppf([0.025, 0.975], n, coverage.P_INSIDE))
    assert coverage.P_INSIDE == pytest.approx(stats.norm.cdf(2) - stats.norm.cdf(-2), rel=1e-15)


@pytest.mark.parametrize("k", [20, 50, 200])
def test_std_range_is_the_chi_quantiles(k):
    # the accuracy std_range states for Wilson-Hilferty's quantiles: 1e-3 for k >= 20
    want = [np.sqrt(stats.chi2.ppf(q, k - 1) / k) for q in (0.025, 0.975)]
    assert coverage.std_range(k) == pytest.approx(want, rel=1e-3 if k < 50 else 2e-4)
    # and it is what np.std of k standard normals does: 95 % of 4000 replications inside
    z = np.random.default_rng(k).standard_normal((4000, k)).std(axis=1)
    lo, hi = coverage.std_range(k)
    frac = np.mean((z >= lo) & (z <= hi))
    assert abs(frac - 0.95) < 4 * np.sqrt(0.95 * 0.05 / 4000)  # 4 binomial sds


def test_calibrated_bars_pass_and_wrong_bars_fail():
    rng = np.random.default_rng(0)
    k, names = 50, [f"p{i}" for i in range(16)]
    sigma = {n: np.full(k, 10.0 ** rng.uniform(-3, 3)) for n in names}
    errors = {n: sigma[n] * rng.standard_normal(k) for n in names}
    good = coverage.judge(errors, sigma)
    assert good["pooled_ok"] and good["pooled_n"] == 800 and good["seeds"] == k
    assert len(good["z_std_outside"]) <= 3  # 0.8 expected; P(> 3) < 1 % under exact bars
    # bars too narrow: coverage erf(1/sqrt 2) = 68 %; too wide: erf(2 sqrt 2) = 99.99 %
    for scale in (0.5, 2.0):
        bad = coverage.judge(errors, {n: scale * s for n, s in sigma.items()})
        assert not bad["pooled_ok"], scale
        assert len(bad["z_std_outside"]) >= 12, (scale, bad["z_std"])
    text = coverage.lines(good)
    assert "-> inside" in text[0] and "0.8 expected by chance" in text[1]
    with pytest.raises(ValueError, match="at least 2 seeds"):
        coverage.std_range(1)
