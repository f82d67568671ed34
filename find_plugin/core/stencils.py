"""Sampling stencils: where each FiND iteration measures, and the gradient those samples give.

A stencil places K sample points around the current position, scaled per axis by the step size
delta (normalised units), and turns the K measured intensities into a finite-difference
gradient estimate.

- :class:`SixPointStencil`: the paper's six points r ± delta e_j.
- :class:`TetrahedralStencil`: 4 points on a regular tetrahedron, the fewest that give a 3D
  gradient (a gradient estimate per 4 measurements instead of 6).
- :class:`CyclingStencil`: ``points`` samples per iteration taken in turn from a fixed cycle of
  directions (for the model-based steps of :mod:`~find_plugin.core.likelihood`).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class Stencil(Protocol):
    """Geometry of one iteration's samples."""

    #: Number of sample points per iteration (measurements per gradient).
    n_points: int

    def offsets(self, delta: np.ndarray) -> np.ndarray:
        """Return the (N, K, 3) sample offsets for per-run, per-axis step sizes ``delta`` (N, 3)."""

    def gradient(self, values: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Return the (N, 3) finite-difference gradient from (N, K) samples at ``offsets``."""


class SixPointStencil:
    """The paper's stencil: r + delta e_x, r - delta e_x, r + delta e_y, ..., r - delta e_z.

    ``gradient`` is (s+ - s-) / (2 delta) per axis, so a gradient step with learning rate lambda is
    exactly the paper's D = lambda / (2 delta) sum_j (s+ - s-) e_j.
    """

    n_points = 6
    _directions = np.array(
        [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float
    )

    def offsets(self, delta: np.ndarray) -> np.ndarray:
        """Return the (N, 6, 3) offsets ±delta_j e_j, in the order +x, -x, +y, -y, +z, -z."""
        return self._directions[None, :, :] * delta[:, None, :]

    def gradient(self, values: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """Return (s+ - s-) / (2 delta) per axis, shape (N, 3)."""
        return (values[:, 0::2] - values[:, 1::2]) / (2.0 * delta)

    def __repr__(self) -> str:
        return "SixPointStencil()"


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
    likelihood.MaximumLikelihoodStep`), one or two points per iteration make the focus follow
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
