"""The FiND focuser: an ask/tell object over a batch of N independent focusing runs.

Everything that runs FiND is a small loop around it, in normalised units::

    focuser = Focuser(start, delta=1.03, learning_rate=1.48)
    for _ in range(60):
        samples = focuser.ask()                 # (N, K, 3) positions to measure
        focuser.tell(measure(samples))          # (N, K) normalised intensities -> moves

The Monte-Carlo benchmarks run 10,000 runs at once; a procedure on real hardware runs N = 1
through the very same code.
"""

from __future__ import annotations

import numpy as np

from . import _validate
from .rules import GradientStep, UpdateRule
from .stencils import SixPointStencil, Stencil


class Focuser:
    """Batched FiND focuser (normalised coordinates: per-axis PSF sigma, intensity / I_max).

    Args:
        start: (3,) or (N, 3) start positions.
        delta: sampling step size; scalar, per axis (3,), per run (N,) or (N, 3).
        learning_rate: learning rate of the default :class:`GradientStep` rule (ignored when
            ``rule`` is given).
        stencil: sampling geometry (default: the paper's six points).
        rule: update rule (default: the paper's gradient step).
        max_step: cap on the length of one displacement, measured as |D * step_scale|; None for
            no cap. A longer step is shortened along its own direction.
        step_scale: (3,) weights of the step length; pass sigma in µm to cap in µm.
        keep_trajectory: store every position (needed for t_focus and plots).
    """

    def __init__(
        self,
        start,
        delta=1.0,
        learning_rate=1.0,
        stencil: Stencil | None = None,
        rule: UpdateRule | None = None,
        max_step: float | None = None,
        step_scale=(1.0, 1.0, 1.0),
        keep_trajectory: bool = True,
    ) -> None:
        start = np.asarray(start, dtype=float)
        if start.ndim == 1:
            start = start[None, :]
        self.position = _validate.finite_array("start", start, (None, 3)).copy()
        self.n_runs = self.position.shape[0]
        _validate.positive("delta", delta)
        self.delta = _validate.per_axis("delta", delta, self.n_runs)
        self.stencil = stencil if stencil is not None else SixPointStencil()
        self.rule = rule if rule is not None else GradientStep(learning_rate)
        self.rule.reset(self.n_runs)
        if max_step is not None:
            _validate.positive("max_step", max_step)
        self.max_step = max_step
        self.step_scale = _validate.positive("step_scale", step_scale).reshape(3)
        self.keep_trajectory = keep_trajectory
        self.iteration = 0
        self.last_step = np.zeros_like(self.position)
        self._trajectory: list[np.ndarray] = [self.position.copy()] if keep_trajectory else []
        self._samples: np.ndarray | None = None

    @property
    def measurements_per_iteration(self) -> int:
        """Get the number of samples (measurements) each iteration takes."""
        return self.stencil.n_points

    @property
    def trajectory(self) -> np.ndarray:
        """Get the (T+1, N, 3) positions at iterations 0..T (iteration 0 is the start)."""
        if not self.keep_trajectory:
            raise RuntimeError("trajectory was not kept (keep_trajectory=False)")
        return np.stack(self._trajectory)

    def ask(self) -> np.ndarray:
        """Return the (N, K, 3) positions to sample in this iteration.

        By default the stencil around the current position. A rule that plans its own samples
        (e.g. around a model estimate rather than the focus) provides
        ``sample_positions(position, delta) -> (N, K, 3) | None``; None falls back to the stencil.
        """
        plan = getattr(self.rule, "sample_positions", None)
        planned = plan(self.position, self.delta) if plan is not None else None
        if planned is None:
            planned = self.position[:, None, :] + self.stencil.offsets(self.delta)
        elif planned.shape != (self.n_runs, self.stencil.n_points, 3):
            raise ValueError(f"rule planned samples of shape {planned.shape}, expected "
                             f"({self.n_runs}, {self.stencil.n_points}, 3)")
        self._samples = planned
        return self._samples

    def tell(self, values, measured_at=None) -> np.ndarray:
        """Apply one iteration from the (N, K) normalised intensities measured at ``ask()``.

        ``measured_at``: the (N, K, 3) positions really measured when they differ from the
        asked ones (e.g. a sample a safety box moved inside it); rules that fit the sample
        positions (the model-based ones) use them. Returns the (N, 3) displacement applied
        (after the step cap).
        """
        if self._samples is None:
            raise RuntimeError("tell() needs a preceding ask()")
        values = _validate.finite_array("values", values, (self.n_runs, self.stencil.n_points))
        samples = self._samples
        if measured_at is not None:
            samples = _validate.finite_array("measured_at", measured_at,
                                             (self.n_runs, self.stencil.n_points, 3))
        step = self.rule.step(self.position, samples, values, self.stencil, self.delta)
        if self.max_step is not None:
            length = np.linalg.norm(step * self.step_scale, axis=1)
            factor = np.minimum(1.0, self.max_step / np.maximum(length, 1e-300))
            step = step * factor[:, None]
        self.position = self.position + step
        self.last_step = step
        self.iteration += 1
        self._samples = None
        if self.keep_trajectory:
            self._trajectory.append(self.position.copy())
        return step

    def __repr__(self) -> str:
        return (
            f"Focuser(n_runs={self.n_runs}, stencil={self.stencil!r}, rule={self.rule!r}, "
            f"iteration={self.iteration})"
        )
