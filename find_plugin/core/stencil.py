"""Sampling stencils: where each FiND iteration measures, and the gradient those samples give.

A stencil places K sample points around the current position, scaled per axis by the step size
delta (normalised units), and turns the K measured intensities into a finite-difference
gradient estimate. The paper's stencil is the six points r ± delta e_j.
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
