"""P(in the target zone) for an estimate's full error covariance (core/zone.py
``probability_inside_exact``), against closed forms it does not use."""

from __future__ import annotations

import math

import numpy as np

from find_plugin.core import TargetZone

ZONE = TargetZone(0.1)


def test_an_error_on_one_axis_only_is_the_normal_interval():
    """All the error on x with sd s: P = erf(r / (s sqrt 2)); the draws' error is about
    0.002 near 0.98 (8192 of them), so 0.01 is far outside it."""
    for s in (0.1, 0.2, 0.3):
        cov = np.diag([s**2, 0.0, 0.0])[None]
        expected = math.erf(ZONE.radius / (s * math.sqrt(2.0)))
        assert abs(ZONE.probability_inside_exact(cov)[0] - expected) < 0.01


def test_an_isotropic_error_agrees_with_the_isotropic_formula():
    """Where trace / 3 is exact (equal variances), both give the chi-square (3 dof) CDF."""
    cov = np.eye(3)[None] * 0.15**2
    assert abs(ZONE.probability_inside_exact(cov)[0]
               - ZONE.probability_inside(np.zeros((1, 3)), cov)[0]) < 0.01


def test_an_elongated_error_leaves_the_zone_more_often_than_trace_over_3_says():
    """sds 0.2, 0.13, 0.05 (a dim pair member's): the isotropic approximation says 0.986;
    the full covariance is below 0.97, and rotating it changes nothing."""
    cov = np.diag([0.2**2, 0.13**2, 0.05**2])
    iso = ZONE.probability_inside(np.zeros((1, 3)), cov[None])[0]
    exact = ZONE.probability_inside_exact(cov[None])[0]
    assert iso > 0.98 and exact < 0.97
    c, s = math.cos(0.7), math.sin(0.7)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    assert abs(ZONE.probability_inside_exact((rot @ cov @ rot.T)[None])[0] - exact) < 0.005


def test_a_non_finite_covariance_is_never_inside():
    cov = np.full((1, 3, 3), np.nan)
    assert ZONE.probability_inside_exact(cov)[0] == 0.0
