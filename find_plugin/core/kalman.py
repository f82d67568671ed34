"""Tracking with an estimate: a blink-aware Kalman filter of the emitter's position and drift.

Normalised units (per-axis PSF sigma; intensity / I_max). State per run: the emitter position
mu (3), its drift velocity w (3, sigma per measurement) and, optionally, the amplitude per
axis A_j (the peak as the samples along axis j see it: a PSF width off the calibrated one on
that axis only scales them). A measurement at x, planned along axis j, reads
s = f A_j exp(-|x - mu|^2 / 2) + noise, the noise additive (variance
1 / SNR^2) or Poisson counts (variance (A N g + B) / N^2), f the fraction of the dwell the
emitter was on.

- **Dynamics**: an interacting multiple model (IMM) of two constant-velocity models, "quiet"
  (white acceleration noise ``q``, sigma^2 per measurement^3, and position diffusion
  ``q_pos``, sigma^2 per measurement, per axis) and "agile" (both ``agile`` times larger, for a
  creep jump or a change of drift), switching with probabilities ``to_agile`` / ``to_quiet``
  per measurement. The quiet model averages over many measurements; the agile one follows a
  step within a few.
- **Blinking** (``blink=True``): a two-state on/off hidden Markov model over the counts
  (:class:`~find_plugin.core.blink_filter.BlinkModel`); every measurement updates the filters
  weighted by its posterior probability of "on the whole dwell" (a probabilistic data
  association): a dark sample neither moves the estimate nor shrinks its uncertainty, which
  grows with the drift model meanwhile, and the first bright sample after it is believed at
  once. A bleached emitter leaves the filter coasting on its drift estimate, and the tracking
  loop's loss rule ends the run. ``blink=False`` keeps the older hard gate instead (a
  measurement ``gate_dark`` sd under its prediction and under :data:`DARK_RATIO` of it is not
  used).
- A measurement ``gate`` sd over its prediction and over 1 / :data:`DARK_RATIO` times it (a
  glitch) is never used.

Every measurement updates the filter (sequential scalar EKF updates), the filter predicts one
measurement ahead, the focus is re-centred on the prediction and the next sample goes to
prediction + delta v, v from a cycle of axis directions (``cycle``: "axes" walks +x, +y, +z,
-x, -y, -z; "z2" adds -z and +z, giving the axial direction half of the samples, where the
lateral axes are averaged over more measurements for the same error in nm).

Tracking starts from a focus (the emitter within ``p0`` sigma of the start); the hardware loop
acquires one with the default focusing method first.
"""

from __future__ import annotations

import numpy as np

from . import _validate
from .blink_filter import BlinkModel, log_normal
from .likelihood import measurement_variance
from .stencils import CyclingStencil

#: A measurement under this fraction of its prediction (and ``gate_dark`` sd under it) counts
#: as dark when ``blink=False``; over its inverse (and ``gate`` sd over it), as a glitch.
DARK_RATIO = 0.35

_CYCLES = {
    "axes": np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1]],
                     dtype=float),
    "z2": np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1],
                    [0, 0, -1], [0, 0, 1]], dtype=float),
}


def _per_axis(name: str, value) -> np.ndarray:
    arr = np.broadcast_to(_validate.non_negative(name, value), (3,)).astype(float)
    return arr


class KalmanTracker:
    """The tracking rule (see the module docstring); use it with
    :class:`~find_plugin.core.likelihood.RulePlacedStencil`.

    Args:
        snr, photons, background: the noise model (scalars or per run (N,)), as for the
            likelihood steps.
        q: acceleration noise of the quiet model, sigma^2 per measurement^3 (scalar or per
            axis); q_pos: its position diffusion, sigma^2 per measurement (scalar or per axis).
        agile: the agile model's noise, in multiples of the quiet one (1 = a single model);
            to_agile, to_quiet: the model switching probabilities per measurement.
        The defaults assume a drift about as fast in µm on every axis, so about 10x smaller
        in axial sigma^2 (the axial PSF ~3x longer than the lateral one): q_pos 5x, q 10x;
        q (1e-13 lateral) is a drift velocity that changes by ~1 nm/s in ~10 s (a sigma of
        0.1 µm, 26 ms per measurement). A larger q lets the velocity wander within the ~5 s
        over which the axial position is averaged (the fast simulation,
        ``bench.tracking_sim``, 30 s runs at 5 nm/s: axial 3.7 nm RMS with 1e-9, 3.1 nm with
        1e-13, the bound for such runs 3.1 nm).
        p0, v0: initial uncertainty of the position (sigma) and of the velocity (sigma per
            measurement; 0.05 is ~200 nm/s laterally at 26 ms per measurement, and drifts of
            1000 nm/s are still followed from a focus). A larger v0 lets the first noisy
            samples set a velocity that a long dark period then coasts on (the fast
            simulation, 67 % dark, 20 s: 8 of 64 runs strayed over 1 sigma from the emitter
            with 0.2, 1 of 64 with 0.05).
        amplitude_q: > 0 tracks the amplitude as a random walk of that variance per
            measurement (a bleaching or blinking emitter); 0 keeps A = 1.
        blink: model the on/off state (see the module docstring); off_prob, on_prob,
            switch_prob: its switching probabilities (:class:`~.blink_filter.BlinkModel`).
        gate, gate_dark: the glitch gate, and the dark gate used when ``blink`` is False.
        cycle: the sample directions, "axes" or "z2".
        misfit: the relative model error the on/off and model weights allow (the position
            update itself uses the noise model alone).
    """

    def __init__(self, snr=None, photons=None, background=0.0, q=(1e-13, 1e-13, 1e-14),
                 q_pos=(1e-6, 1e-6, 2e-7), p0: float = 1.0, v0: float = 0.05,
                 amplitude_q: float = 1e-5, gate: float = 5.0, gate_dark: float = 5.0,
                 agile: float = 100.0, to_agile: float = 0.002, to_quiet: float = 0.05,
                 blink: bool = True,
                 off_prob: float = 0.1, on_prob: float = 0.3, switch_prob: float = 0.05,
                 cycle: str = "axes", misfit: float = 0.05) -> None:
        self.snr, self.photons, self.background = _validate.noise_model(snr, photons,
                                                                         background)
        self.q = _per_axis("q", q)
        self.q_pos = _per_axis("q_pos", q_pos)
        self.p0 = float(_validate.positive("p0", p0))
        self.v0 = float(_validate.positive("v0", v0))
        self.amplitude_q = float(_validate.non_negative("amplitude_q", amplitude_q))
        self.gate = float(_validate.positive("gate", gate))
        self.gate_dark = float(_validate.positive("gate_dark", gate_dark))
        self.agile = float(_validate.positive("agile", agile))
        self.misfit = float(_validate.non_negative("misfit", misfit))
        for name, value in (("to_agile", to_agile), ("to_quiet", to_quiet)):
            if not 0.0 < float(value) < 1.0:
                raise ValueError(f"{name} must be in (0, 1), got {value!r}")
        self.to_agile, self.to_quiet = float(to_agile), float(to_quiet)
        if cycle not in _CYCLES:
            raise ValueError(f"cycle must be one of {sorted(_CYCLES)}, got {cycle!r}")
        self._dirs = _CYCLES[cycle]
        self.blink = (BlinkModel(snr, photons, background, off_prob, on_prob, switch_prob)
                      if blink else None)
        self.cycle = CyclingStencil(1, "axes")  # the first sample (+x), before any plan
        self.points = 1
        self.reset(1)

    def reset(self, n_runs: int) -> None:
        """Forget the filter state (batch of ``n_runs``)."""
        self.n_runs = int(n_runs)
        self.xm: np.ndarray | None = None  # (N, M, D) per-model predicted states
        self.Pm: np.ndarray | None = None  # (N, M, D, D)
        self.mu: np.ndarray | None = None  # (N, M) model probabilities
        self.x: np.ndarray | None = None  # (N, D) the mixed prediction
        self.P: np.ndarray | None = None
        self.cycle.reset()
        self.cycle.offsets(np.ones((1, 3)))  # the first sample used the first direction
        self._next_dir = 1
        self.next_samples: np.ndarray | None = None
        self.on_probability = np.ones(self.n_runs)  # of the last measurement (whole dwell)
        if self.blink is not None:
            self.blink.reset(self.n_runs)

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
        """Get the (N,) amplitude estimate (1 when not tracked): the mean of the per-axis
        amplitudes (each the peak as the samples along that axis see it, which absorbs a
        PSF width off the calibrated one on that axis)."""
        if self.x is None or self.x.shape[1] < 9:
            return np.ones(self.n_runs)
        return self.x[:, 6:9].mean(axis=1)

    @property
    def p_on(self) -> np.ndarray:
        """Get the (N,) probability that the emitter is on now (1 without the blink model)."""
        if self.blink is None or self.blink.p_on is None:
            return np.ones(self.n_runs)
        return self.blink.p_on.copy()

    def covariance(self) -> np.ndarray:
        """Return the (N, 3, 3) covariance of the predicted position."""
        return self.P[:, :3, :3].copy()

    def _variance(self, model: np.ndarray) -> np.ndarray:
        snr = None if self.snr is None else np.asarray(self.snr)[..., None]
        photons = None if self.photons is None else np.asarray(self.photons)[..., None]
        background = np.asarray(self.background)
        background = background[..., None] if background.ndim else background
        return measurement_variance(model, snr, photons, background)

    def _init(self, position: np.ndarray) -> None:
        n = position.shape[0]
        self.n_runs = n
        na = 9 if self.amplitude_q > 0 else 6
        x = np.zeros((n, na))
        x[:, :3] = position
        p = np.zeros((n, na, na))
        p[:, :3, :3] = np.eye(3) * self.p0**2
        p[:, 3:6, 3:6] = np.eye(3) * self.v0**2
        if na == 9:
            x[:, 6:9] = 1.0
            p[:, 6:9, 6:9] = np.eye(3) * 0.2**2
        f = np.eye(na)
        f[:3, 3:6] = np.eye(3)
        qs = []
        for scale in (1.0, self.agile):
            q, qp = self.q * scale, self.q_pos * scale
            qm = np.zeros((na, na))
            qm[:3, :3] = np.diag(q / 3 + qp)
            qm[:3, 3:6] = qm[3:6, :3] = np.diag(q / 2)
            qm[3:6, 3:6] = np.diag(q)
            if na == 9:
                qm[6:9, 6:9] = np.eye(3) * self.amplitude_q * scale
            qs.append(qm)
        self._f, self._q = f, np.array(qs)  # (M, D, D)
        self._pi = np.array([[1.0 - self.to_agile, self.to_agile],
                             [self.to_quiet, 1.0 - self.to_quiet]])
        m = len(qs)
        self.xm = np.repeat(x[:, None], m, axis=1)
        self.Pm = np.repeat(p[:, None], m, axis=1)
        stationary = self.to_quiet / (self.to_quiet + self.to_agile)
        self.mu = np.tile([stationary, 1.0 - stationary], (n, 1))
        self._combine()
        if self.blink is not None and (self.blink.p_on is None or self.blink.p_on.size != n):
            self.blink.reset(n)

    def _combine(self) -> None:
        mu = self.mu
        self.x = np.einsum("nm,nmd->nd", mu, self.xm)
        d = self.xm - self.x[:, None]
        self.P = np.einsum("nm,nmde->nde", mu, self.Pm + d[..., :, None] * d[..., None, :])

    def _update_one(self, sample: np.ndarray, value: np.ndarray) -> None:
        from scipy.special import logsumexp
        tracked = self.xm.shape[2] == 9
        # IMM mixing: each model starts from the mixture of the models it may have come from
        c = self.mu @ self._pi  # (N, M) predicted model probabilities
        wmix = self.mu[:, :, None] * self._pi[None] / np.maximum(c[:, None, :], 1e-300)
        x0 = np.einsum("nij,nid->njd", wmix, self.xm)
        dx = self.xm[:, :, None, :] - x0[:, None, :, :]  # (N, i, j, D)
        p0 = np.einsum("nij,nijde->njde", wmix,
                       self.Pm[:, :, None] + dx[..., :, None] * dx[..., None, :])
        # the measurement as each model predicts it (emitter on)
        u = sample[:, None, :] - x0[..., :3]
        axis = 6 + np.argmax(np.abs(u), axis=2)  # the amplitude of the axis sampled
        a = (np.take_along_axis(x0, axis[..., None], axis=2)[..., 0] if tracked
             else np.ones(c.shape))
        g = np.exp(-0.5 * np.einsum("nmi,nmi->nm", u, u))
        model = a * g
        h = np.zeros_like(x0)
        h[..., :3] = model[..., None] * u
        if tracked:
            np.put_along_axis(h, axis[..., None], g[..., None], axis=2)
        ph = np.einsum("nmij,nmj->nmi", p0, h)
        s = np.einsum("nmi,nmi->nm", h, ph) + self._variance(model)
        v = value[:, None]
        innovation = v - model
        sd = np.sqrt(s)
        # the hypotheses' likelihoods allow a relative model error (a PSF not quite Gaussian)
        log_on = log_normal(v, model, s + (self.misfit * model) ** 2)  # (N, M)
        glitch = (innovation > self.gate * sd) & (v > model / DARK_RATIO)
        if self.blink is not None:
            mixed = np.einsum("nm,nm->n", c, model)
            log_whole, log_rest, log_came = self.blink.update(value, mixed)
            joint_on = log_whole[:, None] + log_on
            log_model = np.logaddexp(joint_on, log_rest[:, None])  # (N, M)
            weight = np.exp(joint_on - log_model)  # P(on the whole dwell | model)
            mixed_on = logsumexp(np.log(np.maximum(c, 1e-300)) + log_on, axis=1)
            self.on_probability = self.blink.posterior(log_whole, log_rest, log_came,
                                                       mixed_on)
        else:
            dark = (innovation < -self.gate_dark * sd) & (v < DARK_RATIO * model)
            weight = (~dark).astype(float)
            log_model = np.where(dark, 0.0, log_on)
            self.on_probability = weight.min(axis=1)
        weight = np.where(glitch, 0.0, weight)
        log_model = np.where(glitch.any(axis=1, keepdims=True), 0.0, log_model)
        # model probabilities
        log_mu = np.log(np.maximum(c, 1e-300)) + log_model
        self.mu = np.exp(log_mu - logsumexp(log_mu, axis=1, keepdims=True))
        # the weighted (probabilistic data association) update of every model
        gain = ph / s[..., None]
        kv = gain * innovation[..., None]
        w = weight[..., None]
        self.xm = x0 + w * kv
        self.Pm = (p0 - (w * gain)[..., :, None] * ph[..., None, :]
                   + (w * (1.0 - w))[..., None] * kv[..., :, None] * kv[..., None, :])
        # predict one measurement ahead
        self.xm = self.xm @ self._f.T
        self.Pm = self._f @ self.Pm @ self._f.T + self._q[None]
        if tracked:
            self.xm[..., 6:9] = np.clip(self.xm[..., 6:9], 0.0, 10.0)
        self._combine()

    def step(self, position, samples, values, stencil, delta) -> np.ndarray:
        """Update with this iteration's samples, predict one measurement ahead, re-centre."""
        if self.xm is None:
            self._init(np.array(position, dtype=float))
        for k in range(samples.shape[1]):
            self._update_one(samples[:, k], values[:, k])
        prediction = self.x[:, :3]
        direction = self._dirs[self._next_dir % len(self._dirs)]
        self._next_dir += 1
        self.next_samples = prediction[:, None, :] + (direction[None, :] * delta)[:, None, :]
        return prediction - position

    def sample_positions(self, position: np.ndarray, delta: np.ndarray) -> np.ndarray | None:
        """Return the (N, 1, 3) next sample, planned around the prediction."""
        return self.next_samples

    def __repr__(self) -> str:
        return (f"KalmanTracker(q={self.q.tolist()}, q_pos={self.q_pos.tolist()}, "
                f"agile={self.agile:g}, blink={self.blink is not None})")
