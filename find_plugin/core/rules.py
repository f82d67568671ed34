"""Update rules: how the samples of one iteration become a displacement.

An update rule is given the current positions, the sample positions and values of one iteration,
and returns the displacement D (normalised units) for every run of the batch. The paper's FiND
rule is :class:`GradientStep`; variants (schedules, lock-in, model-based steps) plug into the same
:class:`~find_plugin.core.focuser.Focuser` loop.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from . import _validate
from .stencil import Stencil


class UpdateRule(Protocol):
    """Maps one iteration's samples to a displacement for each run."""

    def reset(self, n_runs: int) -> None:
        """Prepare for a batch of ``n_runs`` runs (clears any memory)."""

    def step(
        self,
        position: np.ndarray,
        samples: np.ndarray,
        values: np.ndarray,
        stencil: Stencil,
        delta: np.ndarray,
    ) -> np.ndarray:
        """Return the (N, 3) displacement from positions (N, 3), sample positions (N, K, 3),
        normalised intensities (N, K) and per-axis step sizes (N, 3)."""

    # Optional: a rule that decides where to sample next defines
    #     sample_positions(position (N, 3), delta (N, 3)) -> (N, K, 3) positions, or None
    # and Focuser.ask() uses it instead of the stencil around the current position.


class GradientStep:
    """The paper's FiND update: D = lambda * gradient, i.e. lambda/(2 delta) sum_j (s+ - s-) e_j.

    ``learning_rate`` (normalised) may be a scalar, per axis (3,), per run (N,) or (N, 3).
    """

    def __init__(self, learning_rate=1.0) -> None:
        _validate.positive("learning_rate", learning_rate)
        self.learning_rate = learning_rate
        self._lam = np.zeros((0, 3))  # broadcast to the batch by reset()

    def reset(self, n_runs: int) -> None:
        """Broadcast the learning rate to the batch."""
        self._lam = _validate.per_axis("learning_rate", self.learning_rate, n_runs)

    def step(self, position, samples, values, stencil, delta) -> np.ndarray:
        """Return lambda times the stencil's finite-difference gradient."""
        return self._lam * stencil.gradient(values, delta)

    def __repr__(self) -> str:
        return f"GradientStep(learning_rate={self.learning_rate!r})"
