"""core._special against scipy: the chi-square (3 dof) functions the focus path uses without it."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from find_plugin.core._special import chi2_3_ppf, ncx2_3_cdf, norm_sf, variance_upper_factor


def test_ncx2_3_cdf_matches_scipy_everywhere():
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.exponential(5.0, 20_000), np.linspace(0.0, 400.0, 401)])
    for nc in (0.0, 1e-12, 1e-6, 1e-3, 0.5, 3.0, 30.0, 300.0):
        assert np.max(np.abs(ncx2_3_cdf(x, nc) - stats.ncx2.cdf(x, 3, nc))) < 1e-13
    nc = rng.exponential(5.0, x.size)
    assert np.max(np.abs(ncx2_3_cdf(x, nc) - stats.ncx2.cdf(x, 3, nc))) < 1e-13
    assert np.max(np.abs(ncx2_3_cdf(x, 0.0) - stats.chi2.cdf(x, 3))) < 1e-13


def test_edges_and_broadcasting():
    assert ncx2_3_cdf(0.0, 2.0) == 0.0 and ncx2_3_cdf(-1.0, 0.0) == 0.0
    assert ncx2_3_cdf(np.inf, 5.0) == 1.0
    assert ncx2_3_cdf(np.ones((5, 1)), np.ones((1, 4))).shape == (5, 4)
    assert np.allclose(norm_sf([-1.0, 0.0, 2.5]), stats.norm.sf([-1.0, 0.0, 2.5]), atol=1e-16)


@pytest.mark.parametrize("p", [1e-6, 0.1, 0.5, 0.9, 0.98, 0.99, 0.9999])
def test_chi2_3_ppf_matches_scipy(p):
    assert chi2_3_ppf(p) == pytest.approx(stats.chi2.ppf(p, 3), rel=1e-12)


def test_chi2_3_ppf_refuses_a_probability_outside_0_1():
    for p in (0.0, 1.0, -0.1):
        with pytest.raises(ValueError):
            chi2_3_ppf(p)


@pytest.mark.parametrize("dof", [3, 4, 7, 12, 30, 200])
def test_variance_upper_factor_is_the_chi2_one_sigma_bound(dof):
    """n / chi2_n(0.1587): against scipy's quantile within 2 % (Wilson-Hilferty)."""
    exact = dof / stats.chi2.ppf(stats.norm.cdf(-1.0), dof)
    assert float(variance_upper_factor(dof)) == pytest.approx(exact, rel=0.02)
