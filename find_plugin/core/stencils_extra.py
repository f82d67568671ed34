"""More sampling stencils for :class:`~find_plugin.core.focuser.Focuser` (normalised units).

- :class:`TetrahedralStencil`: 4 points on a regular tetrahedron, the fewest that give a 3D
  gradient (a gradient estimate per 4 measurements instead of 6).
- :class:`RepeatedStencil`: any stencil measured ``repeats`` times per iteration (longer
  effective dwell; the gradient averages the repeats).

Both follow the :class:`~find_plugin.core.stencil.Stencil` protocol: ``offsets(delta)`` gives the
(N, K, 3) offsets for per-axis step sizes delta (N, 3), ``gradient(values, delta)`` the (N, 3)
finite-difference gradient from the (N, K) samples.
"""

from __future__ import annotations

import numpy as np

from .stencil import Stencil

_TETRAHEDRON = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]],
                        dtype=float) / np.sqrt(3.0)


class TetrahedralStencil:
    """Four samples at r + delta v_i, v_i the unit vertices of a regular tetrahedron.

    The vertices satisfy sum_i v_i = 0 and sum_i v_i v_i^T = (4/3) I, so the least-squares plane
    through the samples has gradient g_j = 3 / (4 delta_j) sum_i s_i v_ij: exact for a linear
    intensity, and with additive noise nbar its variance per axis is (3/4) nbar^2 / delta^2 —
    the same noise per measurement as the six-point stencil (which gives nbar^2 / (2 delta^2)
    from 6 samples) with a finer granularity (4 measurements per iteration).
    """

    n_points = 4

    def offsets(self, delta: np.ndarray) -> np.ndarray:
        """Return the (N, 4) x 3 offsets delta_j v_ij."""
        return _TETRAHEDRON[None, :, :] * delta[:, None, :]

    def gradient(self, values: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Return the least-squares gradient 3 / (4 delta) sum_i s_i v_i, shape (N, 3)."""
        return 0.75 * (values @ _TETRAHEDRON) / delta

    def __repr__(self) -> str:
        return "TetrahedralStencil()"


class RepeatedStencil:
    """Measure ``base`` ``repeats`` times per iteration and average the repeats' gradients."""

    def __init__(self, base: Stencil, repeats: int) -> None:
        if int(repeats) != repeats or repeats < 1:
            raise ValueError(f"repeats must be an integer >= 1, got {repeats!r}")
        self.base = base
        self.repeats = int(repeats)
        self.n_points = base.n_points * self.repeats

    def offsets(self, delta: np.ndarray) -> np.ndarray:
        """Return the base offsets tiled ``repeats`` times, shape (N, K * repeats, 3)."""
        return np.tile(self.base.offsets(delta), (1, self.repeats, 1))

    def gradient(self, values: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Return the base gradient of the repeat-averaged samples."""
        n = values.shape[0]
        mean = values.reshape(n, self.repeats, self.base.n_points).mean(axis=1)
        return self.base.gradient(mean, delta)

    def __repr__(self) -> str:
        return f"RepeatedStencil({self.base!r}, repeats={self.repeats})"


class ScheduledStencil:
    """``base`` with the step size multiplied by ``scales[i]`` in iteration i (last one after).

    Stateful: every ``offsets`` call is one iteration (the Focuser calls it once per ``ask``),
    ``reset()`` starts again. Useful when the focus starts about one sigma away: samples at
    |u| ~ 1 from the emitter carry the most position information, so the first iteration is
    best sampled with a smaller step (e.g. scales=(0.5, 1.0)).
    """

    def __init__(self, base: Stencil, scales) -> None:
        scales = np.asarray(scales, dtype=float).ravel()
        if scales.size == 0 or np.any(~np.isfinite(scales)) or np.any(scales <= 0):
            raise ValueError(f"scales must be a non-empty sequence of values > 0, got {scales!r}")
        self.base = base
        self.scales = scales
        self.n_points = base.n_points
        self._calls = 0
        self._scale = float(scales[0])

    def reset(self) -> None:
        """Start the schedule again at iteration 0."""
        self._calls = 0

    def offsets(self, delta: np.ndarray) -> np.ndarray:
        """Return the base offsets for delta times this iteration's scale."""
        self._scale = float(self.scales[min(self._calls, self.scales.size - 1)])
        self._calls += 1
        return self.base.offsets(delta * self._scale)

    def gradient(self, values: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Return the base gradient for the step size used at the last ``offsets`` call."""
        return self.base.gradient(values, delta * self._scale)

    def __repr__(self) -> str:
        return f"ScheduledStencil({self.base!r}, scales={self.scales.tolist()!r})"


_AXES_CYCLE = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1]],
                       dtype=float)
_PAIRS_CYCLE = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                        dtype=float)
_CUBE_CYCLE = np.concatenate([_TETRAHEDRON, -_TETRAHEDRON])


class CyclingStencil:
    """``points`` samples per iteration, taken in turn from a fixed cycle of unit directions.

    ``cycle="axes"`` walks +x, +y, +z, -x, -y, -z, ``cycle="pairs"`` +x, -x, +y, -y, +z, -z
    (with ``points=2`` every iteration is an opposite pair), ``cycle="cube"`` the four tetrahedral
    vertices, then their mirror images (after any 4 consecutive cube samples, or any 6 axis
    samples, the directions span the three axes evenly). Iteration i samples directions
    ``i * points ... i * points + points - 1`` (mod the cycle length), scaled per axis by delta.

    With a model-based rule that updates after every iteration (:class:`~find_plugin.core.
    rules_extra.MaximumLikelihoodStep`), one or two points per iteration make the focus follow
    the estimate after every measurement, so the measurements needed to settle are resolved to
    1 or 2 instead of 6. Stateful: every ``offsets`` call is one iteration (the Focuser calls
    it once per ``ask``); ``reset()`` starts the cycle again.

    ``gradient`` is the minimum-norm least-squares gradient of a plane through this
    iteration's samples (a pair of opposite points gives the central difference along their
    direction; a single point gives zero): the plain FiND step can run on it, but the stencil
    is meant for the model-based step, which uses the sample positions themselves.
    """

    def __init__(self, points: int = 1, cycle: str = "cube") -> None:
        if int(points) != points or points < 1:
            raise ValueError(f"points must be an integer >= 1, got {points!r}")
        cycles = {"axes": _AXES_CYCLE, "pairs": _PAIRS_CYCLE, "cube": _CUBE_CYCLE}
        if cycle not in cycles:
            raise ValueError(f"cycle must be one of {sorted(cycles)}, got {cycle!r}")
        self.cycle = cycle
        self._dirs = cycles[cycle]
        self.n_points = int(points)
        self._calls = 0
        self._last = self._dirs[: self.n_points]

    def reset(self) -> None:
        """Start the cycle again at its first direction."""
        self._calls = 0

    def directions(self, iteration: int) -> np.ndarray:
        """Return the (points, 3) unit directions of iteration ``iteration``."""
        idx = (iteration * self.n_points + np.arange(self.n_points)) % len(self._dirs)
        return self._dirs[idx]

    def offsets(self, delta: np.ndarray) -> np.ndarray:
        """Return this iteration's (N, points, 3) offsets delta_j v_ij."""
        self._last = self.directions(self._calls)
        self._calls += 1
        return self._last[None, :, :] * delta[:, None, :]

    def gradient(self, values: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Return the minimum-norm plane gradient through the last iteration's samples."""
        off = self._last[None, :, :] * delta[:, None, :]  # (N, K, 3)
        centred = off - off.mean(axis=1, keepdims=True)
        v = values - values.mean(axis=1, keepdims=True)
        return np.einsum("nkj,nk->nj", np.linalg.pinv(centred).transpose(0, 2, 1), v)

    def __repr__(self) -> str:
        return f"CyclingStencil(points={self.n_points}, cycle={self.cycle!r})"
