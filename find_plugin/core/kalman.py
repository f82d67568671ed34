"""Tracking with an estimate: an extended Kalman filter of the emitter's position and drift.

Normalised units (per-axis PSF sigma; intensity / I_max). State per run: the emitter position
mu (3) and its drift velocity w (3, sigma per measurement), optionally the amplitude A. Model:
constant velocity with white acceleration noise ``q`` (sigma^2 per measurement^3) and a small
position diffusion ``q_pos`` (sigma^2 per measurement); a measurement at x reads
s = A exp(-|x - mu|^2 / 2) + noise, the noise additive (variance 1 / SNR^2) or Poisson counts
(variance (A N g + B) / N^2). Every measurement updates the filter (sequential scalar EKF
updates), the filter predicts one measurement ahead, the focus is re-centred on the prediction
and the next sample goes to prediction + delta v (v cycling over +-x, +-y, +-z), where one
sample carries the most position information.

Tracking starts from a focus (the emitter within ``p0`` sigma of the start); the hardware loop
acquires one with the default focusing method first. Compared with the memoryless FiND step,
the filter averages over many measurements and follows a constant drift without lag.
"""

from __future__ import annotations

import numpy as np

from . import _validate
from .likelihood import measurement_variance
from .stencils import CyclingStencil

#: A measurement under this fraction of its prediction (and ``gate_dark`` sd under it) counts
#: as dark (a blink); over its inverse (and ``gate`` sd over it), as a glitch.
DARK_RATIO = 0.35


class KalmanTracker:
    """The tracking rule (see the module docstring); use it with
    :class:`~find_plugin.core.likelihood.RulePlacedStencil`.

    Args:
        snr, photons, background: the noise model (scalars or per run (N,)), as for the
            likelihood steps.
        q: acceleration noise, sigma^2 per measurement^3 (how fast the drift velocity may
            change); q_pos: position diffusion, sigma^2 per measurement.
        p0, v0: initial uncertainty of the position (sigma) and of the velocity (sigma per
            measurement).
        amplitude_q: > 0 tracks the amplitude as a random walk of that variance per
            measurement (a bleaching or blinking emitter); 0 keeps A = 1.
        gate, gate_dark: a measurement more than ``gate`` standard deviations of its
            prediction above it and over 1 / :data:`DARK_RATIO` times it (a glitch), or
            ``gate_dark`` below it and under :data:`DARK_RATIO` times it (the emitter blinked
            off), is not used: a short blink or a glitch must not pull the estimate away. A
            bleached emitter then leaves the filter where it was, and the tracking loop's loss
            rule ends the run. (An emitter that blinks off for long still loses the filter:
            track blinking emitters with the memoryless "paper" step.)
    """

    def __init__(self, snr=None, photons=None, background=0.0, q: float = 1e-7,
                 q_pos: float = 1e-7, p0: float = 1.0, v0: float = 0.02,
                 amplitude_q: float = 1e-5, gate: float = 5.0, gate_dark: float = 5.0
                 ) -> None:
        self.snr, self.photons, self.background = _validate.noise_model(snr, photons,
                                                                         background)
        self.q = float(_validate.non_negative("q", q))
        self.q_pos = float(_validate.non_negative("q_pos", q_pos))
        self.p0 = float(_validate.positive("p0", p0))
        self.v0 = float(_validate.positive("v0", v0))
        self.amplitude_q = float(_validate.non_negative("amplitude_q", amplitude_q))
        self.gate = float(_validate.positive("gate", gate))
        self.gate_dark = float(_validate.positive("gate_dark", gate_dark))
        self.cycle = CyclingStencil(1, "axes")
        self.points = 1
        self.reset(1)

    def reset(self, n_runs: int) -> None:
        """Forget the filter state (batch of ``n_runs``)."""
        self.n_runs = int(n_runs)
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.cycle.reset()
        self.cycle.offsets(np.ones((1, 3)))  # the first sample used the first direction
        self.next_samples: np.ndarray | None = None

    @property
    def estimate(self) -> np.ndarray | None:
        """Get the (N, 3) predicted emitter position (None before the first measurement)."""
        return None if self.x is None else self.x[:, :3].copy()

    @property
    def velocity(self) -> np.ndarray | None:
        """Get the (N, 3) drift velocity estimate (sigma per measurement)."""
        return None if self.x is None else self.x[:, 3:6].copy()

    @property
    def amplitude(self) -> np.ndarray:
        """Get the (N,) amplitude estimate (1 when not tracked)."""
        if self.x is None or self.x.shape[1] < 7:
            return np.ones(self.n_runs)
        return self.x[:, 6].copy()

    def covariance(self) -> np.ndarray:
        """Return the (N, 3, 3) covariance of the predicted position."""
        return self.P[:, :3, :3].copy()

    def _variance(self, model: np.ndarray) -> np.ndarray:
        return measurement_variance(model, self.snr, self.photons, self.background)

    def _init(self, position: np.ndarray) -> None:
        n = position.shape[0]
        na = 7 if self.amplitude_q > 0 else 6
        self.x = np.zeros((n, na))
        self.x[:, :3] = position
        self.P = np.zeros((n, na, na))
        self.P[:, :3, :3] = np.eye(3) * self.p0**2
        self.P[:, 3:6, 3:6] = np.eye(3) * self.v0**2
        if na == 7:
            self.x[:, 6] = 1.0
            self.P[:, 6, 6] = 0.2**2
        f = np.eye(na)
        f[:3, 3:6] = np.eye(3)
        qm = np.zeros((na, na))
        qm[:3, :3] = np.eye(3) * (self.q / 3 + self.q_pos)
        qm[:3, 3:6] = qm[3:6, :3] = np.eye(3) * self.q / 2
        qm[3:6, 3:6] = np.eye(3) * self.q
        if na == 7:
            qm[6, 6] = self.amplitude_q
        self._f, self._q = f, qm

    def step(self, position, samples, values, stencil, delta) -> np.ndarray:
        """Update with this iteration's samples, predict one measurement ahead, re-centre."""
        if self.x is None:
            self._init(np.array(position, dtype=float))
        tracked = self.x.shape[1] == 7
        for k in range(samples.shape[1]):
            u = samples[:, k] - self.x[:, :3]
            a = self.x[:, 6] if tracked else 1.0
            g = np.exp(-0.5 * np.einsum("ni,ni->n", u, u))
            h = np.zeros_like(self.x)
            h[:, :3] = (a * g)[:, None] * u
            if tracked:
                h[:, 6] = g
            ph = np.einsum("nij,nj->ni", self.P, h)
            s = np.einsum("ni,ni->n", h, ph) + self._variance(a * g)
            innovation = values[:, k] - a * g
            # a measurement far off the prediction is not believed: far below it and darker
            # than a fraction of it, the emitter is probably dark for the moment (a blink); far
            # above it and a multiple of it, a glitch. The ratios keep a measurement that a
            # slightly wrong PSF width puts many noise sd off (at high SNR) in use: rejecting
            # those on one side only would bias the estimate
            sd = np.sqrt(s)
            model = a * g
            dark = (innovation < -self.gate_dark * sd) & (values[:, k] < DARK_RATIO * model)
            glitch = (innovation > self.gate * sd) & (values[:, k] > model / DARK_RATIO)
            use = ~(dark | glitch)
            gain = np.where(use[:, None], ph / s[:, None], 0.0)
            self.x = self.x + gain * innovation[:, None]
            self.P = self.P - gain[:, :, None] * ph[:, None, :]
            self.x = self.x @ self._f.T
            self.P = self._f @ self.P @ self._f.T + self._q
            if tracked:
                self.x[:, 6] = np.clip(self.x[:, 6], 0.0, 10.0)
        prediction = self.x[:, :3]
        self.next_samples = prediction[:, None, :] + self.cycle.offsets(delta)
        return prediction - position

    def sample_positions(self, position: np.ndarray, delta: np.ndarray) -> np.ndarray | None:
        """Return the (N, 1, 3) next sample, planned around the prediction."""
        return self.next_samples

    def __repr__(self) -> str:
        return f"KalmanTracker(q={self.q:g}, q_pos={self.q_pos:g})"
