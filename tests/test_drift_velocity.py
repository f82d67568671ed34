"""core.drift_velocity: the least-squares drift velocity a tracking run measures."""

import numpy as np
import pytest

from find_plugin.core.drift_velocity import DriftVelocity


def test_drift_velocity_recovers_a_linear_drift():
    est = DriftVelocity(window_s=10.0)
    rng = np.random.default_rng(0)
    for t in np.arange(0, 30, 0.1):
        v = est.add(t, np.array([0.003, -0.004, 0.0]) * t + rng.normal(0, 0.002, 3))
    np.testing.assert_allclose(v, [0.003, -0.004, 0.0], atol=4e-4)


def test_drift_velocity_forgets_what_left_the_window_and_needs_three_points():
    est = DriftVelocity(window_s=5.0)
    assert np.all(est.add(0.0, [0.0, 0.0, 0.0]) == 0)
    assert np.all(est.add(1.0, [1.0, 0.0, 0.0]) == 0)  # two points: no slope yet
    for t in np.arange(2.0, 25.0):  # the first 15 s move at 1 um/s, then the stage stands
        est.add(t, [min(t, 15.0), 0.0, 0.0])
    np.testing.assert_allclose(est.velocity(), 0.0, atol=1e-12)
    with pytest.raises(ValueError, match="velocity_window_s"):
        DriftVelocity(window_s=0)
