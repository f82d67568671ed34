"""Update rules: how the samples of one iteration become a displacement.

An update rule is given the current positions, the sample positions and values of one iteration,
and returns the displacement D (normalised units) for every run of the batch. The paper's FiND
rule is :class:`GradientStep`; :class:`ScheduledGradientStep` is the same step with a
learning-rate schedule (:func:`harmonic_schedule`, :func:`lock_in_step`). The model-based steps
live in :mod:`~find_plugin.core.likelihood`. All plug into the same
:class:`~find_plugin.core.focuser.Focuser` loop.

Lock-in: constant lambda while approaching, then annealed ~ 1/t near focus — a Robbins-Monro step
of size lambda / (1 + n / tau) moves the focus to the running average of the n most recent
gradient targets, so the position noise keeps falling instead of settling at the constant-lambda
floor.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from . import _validate
from .stencils import Stencil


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


class RuleCapabilities(Protocol):
    """What a rule that keeps a model of the emitter may offer beyond :class:`UpdateRule`.

    Every attribute is optional: :class:`~find_plugin.core.methods.Method` reads each through
    one accessor with a default (:data:`CAPABILITIES`), and the hardware loops ask the method,
    never the rule. Shapes are per run of the batch (N runs), positions normalised.
    """

    #: (N, 3) emitter-position estimate (attribute or property; None before the first fit).
    estimate: np.ndarray | None
    #: (N,) fitted emitter amplitude in units of I_max (read when ``fit_amplitude``).
    amplitude: np.ndarray
    #: whether ``amplitude`` is fitted (False: the calibrated I_max is taken as known).
    fit_amplitude: bool
    #: relative uncertainty of the PSF sigma the in-zone decision allows for.
    sigma_spread: float
    #: posterior probability of the focus being in the zone at which "in zone" is declared.
    decide_probability: float
    #: per run, whether the rule has seen enough to decide at all (e.g. a full sample cycle).
    can_decide: bool | np.ndarray
    #: (N,) the emitter's relative brightness noise per sample beyond the noise model (flicker,
    #: technical noise) that the counts showed (None: the rule assumes its noise model), and
    #: (N,) how many samples it rests on.
    flicker: np.ndarray | None
    flicker_samples: np.ndarray

    def covariance(self) -> np.ndarray:
        """Return the (N, 3, 3) posterior covariance of ``estimate``."""

    def fit_conflict(self) -> list[str]:
        """Return, per run, why the fit no longer describes the counts ("" while it does)."""


#: The optional capabilities of :class:`RuleCapabilities` and their defaults for a rule that
#: lacks one (None: "the method has no such thing").
CAPABILITIES = {"estimate": None, "amplitude": None, "fit_amplitude": False,
                "sigma_spread": 0.0, "decide_probability": None, "can_decide": True,
                "covariance": None, "fit_conflict": None, "flicker": None, "flicker_samples": 0}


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


# -- schedules and lock-in ------------------------------------------------------------------
Schedule = Callable[[np.ndarray], np.ndarray]


# -- schedules and lock-in ------------------------------------------------------------------
def harmonic_schedule(lock_in_after: int, tau: float) -> Schedule:
    """Return the multiplier t -> 1 for t < lock_in_after, else 1 / (1 + (t - lock_in_after) / tau).

    ``t`` is the iteration index (0 for the first step). tau is the averaging length in
    iterations: after n lock-in iterations the step averages about tau + n gradient samples.
    """
    if int(lock_in_after) != lock_in_after or lock_in_after < 0:
        raise ValueError(f"lock_in_after must be an integer >= 0, got {lock_in_after!r}")
    _validate.positive("tau", tau)

    def schedule(t: np.ndarray) -> np.ndarray:
        return 1.0 / (1.0 + np.maximum(0.0, np.asarray(t, dtype=float) - lock_in_after) / tau)

    schedule.lock_in_after = int(lock_in_after)  # type: ignore[attr-defined]
    schedule.tau = float(tau)  # type: ignore[attr-defined]
    return schedule


class ScheduledGradientStep:
    """The FiND gradient step with learning rate lambda * schedule(t), t = iterations so far.

    The step itself is the core :class:`GradientStep`; only its size changes with t.
    """

    def __init__(self, learning_rate, schedule: Schedule) -> None:
        self.base = GradientStep(learning_rate)
        self.schedule = schedule
        self._t = np.zeros(1, dtype=int)

    @property
    def learning_rate(self):
        """Get the initial learning rate lambda (normalised)."""
        return self.base.learning_rate

    def reset(self, n_runs: int) -> None:
        """Clear the iteration counters of a batch of ``n_runs`` runs."""
        self.base.reset(n_runs)
        self._t = np.zeros(n_runs, dtype=int)

    def step(self, position, samples, values, stencil, delta) -> np.ndarray:
        """Return schedule(t) times the FiND gradient step."""
        factor = self.schedule(self._t)
        self._t = self._t + 1
        return np.asarray(factor, dtype=float).reshape(-1, 1) * self.base.step(
            position, samples, values, stencil, delta)

    def __repr__(self) -> str:
        return f"ScheduledGradientStep(learning_rate={self.learning_rate!r})"


def lock_in_step(learning_rate, lock_in_after: int, tau: float) -> ScheduledGradientStep:
    """Return the FiND step with a lock-in phase: constant lambda, then harmonic annealing."""
    return ScheduledGradientStep(learning_rate, harmonic_schedule(lock_in_after, tau))
