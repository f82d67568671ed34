"""Monte-Carlo driver: runs a batch :class:`~find_plugin.core.Focuser` on simulated emitters.

The loop is the same ask/tell loop every other driver uses; only the measurement comes from a
noise model instead of a counter. Emitters sit at the origin of normalised coordinates unless a
drift moves them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core import Focuser, TargetZone, gaussian_psf


@dataclass
class FocusRuns:
    """Outcome of a Monte-Carlo batch (normalised units)."""

    offsets: np.ndarray  # (T+1, N, 3) focus position minus emitter position per iteration
    intensity: np.ndarray  # (T+1, N) noiseless intensity collected at each iteration's position
    measurements_per_iteration: int
    zone: TargetZone

    @property
    def n_runs(self) -> int:
        """Get the number of runs N."""
        return self.offsets.shape[1]

    @property
    def t_focus(self) -> np.ndarray:
        """Get the first iteration inside the target zone per run (-1 if never)."""
        return self.zone.t_focus(self.offsets)

    def success(self, iterations: int | None = None) -> np.ndarray:
        """Return the paper's success criterion per run over the first ``iterations``."""
        end = None if iterations is None else iterations + 1
        return self.zone.success(self.offsets[:end], self.intensity[:end])

    def entered_within(self, iterations: int) -> np.ndarray:
        """Return per run whether the zone was entered within ``iterations``."""
        t = self.t_focus
        return (t >= 0) & (t <= iterations)


def random_directions(n: int, rng: np.random.Generator) -> np.ndarray:
    """Return (n, 3) unit vectors uniform on the sphere."""
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def random_starts(n: int, r0, rng: np.random.Generator) -> np.ndarray:
    """Return (n, 3) starts at distance ``r0`` (scalar or (n,)) in random directions."""
    return random_directions(n, rng) * np.reshape(np.asarray(r0, dtype=float), (-1, 1))


def run_focus(
    focuser: Focuser,
    noise,
    iterations: int,
    rng: np.random.Generator,
    drift: Callable[[int, np.random.Generator], np.ndarray] | None = None,
    brightness: Callable[[int, np.random.Generator], np.ndarray] | None = None,
    eps: float = 0.1,
) -> FocusRuns:
    """Run ``iterations`` FiND iterations of ``focuser`` against emitters with ``noise``.

    ``drift(i, rng)`` returns the (N, 3) emitter displacement during iteration i (normalised);
    ``brightness(i, rng)`` returns an (N,) or (N, K) multiplier of the emitter signal (blinking,
    bleaching). The noiseless intensity at the focus after each iteration is recorded.
    """
    n = focuser.n_runs
    emitter = np.zeros((n, 3))
    offsets = np.empty((iterations + 1, n, 3))
    offsets[0] = focuser.position - emitter
    for i in range(iterations):
        samples = focuser.ask()
        g = gaussian_psf(samples - emitter[:, None, :])
        if brightness is not None:
            b = np.asarray(brightness(i, rng), dtype=float)
            g = g * (b[:, None] if b.ndim == 1 else b)
        focuser.tell(noise.measure(g, rng))
        if drift is not None:
            emitter = emitter + drift(i, rng)
        offsets[i + 1] = focuser.position - emitter
    return FocusRuns(offsets=offsets, intensity=gaussian_psf(offsets),
                     measurements_per_iteration=focuser.measurements_per_iteration,
                     zone=TargetZone(eps))
