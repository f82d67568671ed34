"""The shoulder fit (core/survey/shoulder_fit.py): a dim emitter 2-3 sigma beside one 3-7 times
brighter, located from the designed probes' counts; no emitter where there is none."""

from __future__ import annotations

import numpy as np
import pytest

from find_plugin.core.survey.shoulder_fit import (
    NEIGHBOUR_STEP,
    OWN_POINTS,
    OWN_RING,
    fit_shoulder,
    shoulder_design,
)
from find_plugin.core.survey.widths import WidthPrior
from find_plugin.loops.survey_shoulder import SHOULDER_EVIDENCE

PRIOR = WidthPrior(np.zeros(2), np.full(2, 0.05))
BACKGROUND = 11.0  # counts per dwell


def _scene(rng, *, own_counts: float, rounds: int = 6, flicker: float = 0.1):
    """A dim emitter near its start (0.3 sigma sd) and a neighbour 2-3 sigma off, 3-7 times
    brighter (or own_counts 0: none); returns (design, counts, the neighbour's focus, truth)."""
    own = rng.normal(0.0, 0.3, 2)
    phi, d = rng.uniform(0, 2 * np.pi), rng.uniform(2.0, 3.0)
    nb = own + d * np.array([np.cos(phi), np.sin(phi)])
    nb_amp = (own_counts if own_counts > 0 else 300.0) * rng.uniform(3.0, 7.0)
    seen = nb + rng.normal(0.0, 0.05, 2)  # where the neighbour's focus ended
    design = shoulder_design(seen)

    def g(centre):
        return np.exp(-0.5 * np.sum((design - centre) ** 2, axis=1))

    lam = own_counts * g(own) + nb_amp * g(nb)
    counts = np.array([rng.poisson(BACKGROUND + max(1 + flicker * rng.standard_normal(), 0)
                                   * lam) for _ in range(rounds)])
    return design, counts, seen, own


def test_design_rings_the_start_and_the_neighbour() -> None:
    nb = np.array([2.2, 0.5])
    d = shoulder_design(nb)
    assert d.shape == (1 + OWN_POINTS + 5, 2)
    np.testing.assert_allclose(d[0], 0.0)
    np.testing.assert_allclose(np.hypot(*d[1:1 + OWN_POINTS].T), OWN_RING)
    # the ring starts on the side away from the neighbour
    assert float(d[1] @ nb) < 0
    np.testing.assert_allclose(d[1 + OWN_POINTS], nb)
    np.testing.assert_allclose(np.abs(d[2 + OWN_POINTS:] - nb).sum(axis=1), NEIGHBOUR_STEP)


def test_locates_the_dim_emitter_in_the_shoulder() -> None:
    """40 scenes, flicker 10 %: the own emitter located to within its stated error and
    0.15 sigma RMS per axis, with the evidence a claim needs in nearly all."""
    rng = np.random.default_rng(20261222)
    errors, z, strong = [], [], 0
    for _ in range(40):
        design, counts, seen, own = _scene(rng, own_counts=rng.uniform(200.0, 450.0))
        fit = fit_shoulder(design, counts, BACKGROUND, seen, 0.0, PRIOR)
        errors.append(fit.own_xy - own)
        z.append((fit.own_xy - own) / fit.own_sd)
        strong += fit.evidence >= SHOULDER_EVIDENCE
    errors, z = np.array(errors), np.array(z)
    assert np.all(np.sqrt(np.mean(errors**2, axis=0)) <= 0.15)
    # the stated sd is not smaller than the error: |z| beyond 4 happens 6e-5 of the time
    assert np.all(np.abs(z) <= 4.0)
    assert strong >= 36


def test_no_emitter_has_no_evidence() -> None:
    """60 scenes without the own emitter: the evidence (about chi-square with 3 degrees of
    freedom) stays below the claim's limit in every one (P 2e-5 each beyond it)."""
    rng = np.random.default_rng(7)
    evidence = [fit_shoulder(*_take(_scene(rng, own_counts=0.0)), PRIOR).evidence
                for _ in range(60)]
    assert max(evidence) < SHOULDER_EVIDENCE
    assert np.median(evidence) < 3.0


def _take(scene):
    design, counts, seen, _ = scene
    return design, counts, BACKGROUND, seen, 0.0


def test_neighbour_light_follows_its_depth_profile() -> None:
    rng = np.random.default_rng(3)
    design, counts, seen, _ = _scene(rng, own_counts=300.0)
    fit = fit_shoulder(design, counts, BACKGROUND, seen, 0.5, PRIOR)
    at = np.array([[*fit.neighbour_xy, 0.0], [*fit.neighbour_xy, 0.5], [*fit.neighbour_xy, 1.5]])
    light = fit.neighbour_counts(at)
    assert light[0] == pytest.approx(fit.neighbour_counts_plane)
    # in the plane 0.5 axial sigmas from its focus: brightest at the focus's depth
    np.testing.assert_allclose(light[1:] / light[0], np.exp(-0.5 * np.array([0.0, 1.0])
                                                            + 0.5 * 0.25))


def test_needs_a_finite_round() -> None:
    with pytest.raises(ValueError, match="finite round"):
        fit_shoulder(shoulder_design([2.0, 0.0]), np.full((2, 12), np.nan), BACKGROUND,
                     [2.0, 0.0], 0.0, PRIOR)
