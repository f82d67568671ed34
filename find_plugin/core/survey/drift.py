"""Follow the sample drift during a long survey from the offsets that focusing reveals.

Each emitter i has a listed position p_i (from a coarse scan or a user's list) and, once FiND
has focused on it at time t_i, a focused position f_i. The offset ``d_i = f_i - p_i`` is the
sample drift at t_i plus the emitter's listing error. :class:`DriftTracker` filters these offsets
and predicts the drift at the next emitter's time, to be added to that emitter's listed position
before focusing (the drift of a 2 h survey is tens of µm, FiND's capture range ~3 sigma).

Model, per axis (x, y, z independent; µm and s throughout):

- the drift is ``d(t)`` with velocity ``v(t)``; ``d`` diffuses with ``random_walk_um_per_sqrt_s``
  (its spread grows as ``rw * sqrt(dt)``) and ``v`` with ``velocity_walk_um_per_s_per_sqrt_s``
  (a slowly changing drift speed);
- a measured offset is ``d(t_i) + e_i``, ``e_i`` with standard deviation
  ``measurement_sigma_um`` (the listing error, ~0.5-2 PSF sigma, and the focus error).

Drift, not depth: a list's entries share a constant offset ``b`` from where the emitters are (a
coarse scan in one plane lists every emitter at that plane's z, while the emitters sit at their
own depths around it, at a mean depth ``b_z`` off the plane; a list from another session can be
offset as a whole). With ``list_offset_sigma_um`` the state gains ``b`` (constant, that prior
standard deviation): a listed emitter's offset measures ``d(t) + b``, while a direct drift
measurement (an anchor, a reference emitter) measures ``d(t)`` alone, so the offsets' common
part goes to ``b`` and only their change over time to the drift.

It is a Kalman filter on the state (d, v) per axis, (d, v, b) with the list offset. A
measurement is tested before use: its innovation (measured minus predicted offset) over the
innovation covariance gives a chi-square with 3 degrees of freedom, rejected above the
``gate_probability`` quantile (a wrong emitter, off by a neighbour's distance, or a failed
focus). Rejections that come ``readmit_after`` in a row and agree with each other are taken as
real: if they share one offset once the estimated velocity is taken out, as a jump of the sample
(the offset is re-initialised from them, the velocity kept); if they only lie on a common
straight line, as a wrong velocity estimate (both re-initialised; this happens when the very
first measurement was an outlier). A measurement flagged ``ok=False`` (a focus that reported
failure) is ignored.

The filter's own ``prediction_sigma_um`` is the standard deviation of its prediction error when
the model holds; :func:`steady_state_prediction_sigma` gives its long-run value for regularly
spaced emitters, the figure to compare with the capture range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import _validate

#: Default per-axis measurement noise (µm): a listing error of one PSF sigma (x, y, z).
DEFAULT_MEASUREMENT_SIGMA_UM = (0.12, 0.10, 0.37)


@dataclass(frozen=True)
class DriftUpdate:
    """What :meth:`DriftTracker.update` did with one measurement.

    ``status`` is ``"accepted"``, ``"rejected"`` (outside the gate; kept pending in case it is
    the start of a jump), ``"readmitted"`` (this and the previous rejections agreed: a jump was
    re-acquired) or ``"ignored"`` (``ok=False``). ``chi2`` is the innovation's chi-square
    (3 degrees of freedom; nan when ignored), ``innovation_um`` the measured minus the predicted
    offset (µm).
    """

    status: str
    chi2: float
    innovation_um: np.ndarray

    @property
    def accepted(self) -> bool:
        """Return True when the measurement went into the estimate."""
        return self.status in ("accepted", "readmitted")


def _per_axis(name: str, value, check=_validate.positive) -> np.ndarray:
    """``value`` (a scalar or (x, y, z)) as a (3,) float array, each checked by ``check``."""
    arr = check(name, value)
    if arr.ndim == 0:
        arr = np.full(3, float(arr))
    if arr.shape != (3,):
        raise ValueError(f"{name} must be a scalar or (x, y, z), got {value!r}")
    return arr.astype(float)


def _per_axis_nonneg(name: str, value) -> np.ndarray:
    return _per_axis(name, value, _validate.non_negative)


def _transition(dt: float, q_d: np.ndarray, q_v: np.ndarray, n: int = 2
                ) -> tuple[np.ndarray, np.ndarray]:
    """F (n, n) and per-axis Q (3, n, n) for a time step dt (n = 3: the constant list offset)."""
    f = np.eye(n)
    f[0, 1] = dt
    q = np.zeros((3, n, n))
    q[:, 0, 0] = q_d * dt + q_v * dt**3 / 3.0
    q[:, 0, 1] = q[:, 1, 0] = q_v * dt**2 / 2.0
    q[:, 1, 1] = q_v * dt
    return f, q


def steady_state_prediction_sigma(
    interval_s: float,
    measurement_sigma_um=DEFAULT_MEASUREMENT_SIGMA_UM,
    random_walk_um_per_sqrt_s=0.002,
    velocity_walk_um_per_s_per_sqrt_s=2e-5,
) -> np.ndarray:
    """Return the long-run (3,) standard deviation (µm) of the drift prediction error.

    For emitters every ``interval_s`` and every measurement accepted, the filter's prediction
    covariance converges to the solution of the discrete Riccati equation; this is the square
    root of its offset term per axis: the bound on the RMS prediction error when the model holds.
    """
    from scipy import linalg
    dt = float(_validate.positive("interval_s", interval_s))
    r = _per_axis("measurement_sigma_um", measurement_sigma_um) ** 2
    q_d = _per_axis_nonneg("random_walk_um_per_sqrt_s", random_walk_um_per_sqrt_s) ** 2
    q_v = _per_axis_nonneg("velocity_walk_um_per_s_per_sqrt_s",
                           velocity_walk_um_per_s_per_sqrt_s) ** 2
    f, q = _transition(dt, q_d, q_v)
    h = np.array([[1.0], [0.0]])
    out = np.empty(3)
    for k in range(3):
        qk = q[k] + 1e-30 * np.eye(2)  # keep the equation well posed when a noise term is 0
        p = linalg.solve_discrete_are(f.T, h, qk, np.array([[r[k]]]))
        out[k] = math.sqrt(p[0, 0])
    return out


class DriftTracker:
    """Kalman filter of the sample drift (offset and velocity per axis), with outlier gating.

    Parameters (physical units; defaults a survey of nanodiamonds would accept):

    measurement_sigma_um
        Standard deviation of one measured offset per axis (µm): the listing error plus the focus
        error. Default one PSF sigma, (0.12, 0.10, 0.37); a list from a fine coarse scan can use
        its fitted position errors (pass ``sigma_um`` to :meth:`update`).
    random_walk_um_per_sqrt_s
        Random-walk part of the drift (µm/sqrt(s)): its unpredictable spread after dt seconds is
        this times sqrt(dt). Default 0.002 (2 nm/sqrt(s): 8 nm between emitters 15 s apart).
    velocity_walk_um_per_s_per_sqrt_s
        How fast the drift velocity itself wanders (µm/s per sqrt(s)). Default 2e-5 (the
        velocity changes by ~1 nm/s per hour).
    initial_offset_sigma_um
        Prior uncertainty of the drift before the first measurement (µm). Default 10.
    initial_velocity_sigma_um_per_s
        Prior uncertainty of the drift velocity (µm/s). Default 0.02 (20 nm/s).
    list_offset_sigma_um
        Prior standard deviation (µm, per axis) of a constant offset shared by every listed
        position (see the module docstring); None (default): no such offset.
    gate_probability
        Share of good measurements the chi-square gate lets through. Default 0.999.
    readmit_after
        Consecutive, mutually consistent rejections that are taken as a real jump. Default 3.
    """

    def __init__(
        self,
        *,
        measurement_sigma_um=DEFAULT_MEASUREMENT_SIGMA_UM,
        random_walk_um_per_sqrt_s=0.002,
        velocity_walk_um_per_s_per_sqrt_s=2e-5,
        initial_offset_sigma_um=10.0,
        initial_velocity_sigma_um_per_s=0.02,
        gate_probability: float = 0.999,
        readmit_after: int = 3,
        list_offset_sigma_um=None,
    ) -> None:
        from scipy import stats
        self._r = _per_axis("measurement_sigma_um", measurement_sigma_um) ** 2
        self._q_d = _per_axis_nonneg("random_walk_um_per_sqrt_s", random_walk_um_per_sqrt_s) ** 2
        self._q_v = _per_axis_nonneg("velocity_walk_um_per_s_per_sqrt_s",
                                     velocity_walk_um_per_s_per_sqrt_s) ** 2
        p_d = _per_axis("initial_offset_sigma_um", initial_offset_sigma_um) ** 2
        p_v = _per_axis("initial_velocity_sigma_um_per_s", initial_velocity_sigma_um_per_s) ** 2
        gp = float(gate_probability)
        if not np.isfinite(gp) or not 0.0 < gp < 1.0:
            raise ValueError(f"gate_probability must be in (0, 1), got {gate_probability!r}")
        if int(readmit_after) != readmit_after or readmit_after < 2:
            raise ValueError(f"readmit_after must be an integer >= 2, got {readmit_after!r}")
        self._gate = float(stats.chi2.ppf(gp, 3))
        self._gate_probability = gp
        self._readmit_after = int(readmit_after)
        n = 2 if list_offset_sigma_um is None else 3
        self._n = n
        self._x = np.zeros((3, n))  # (offset, velocity[, list offset]) per axis
        self._p = np.zeros((3, n, n))
        self._p[:, 0, 0] = p_d
        self._p[:, 1, 1] = p_v
        if n == 3:
            self._p[:, 2, 2] = _per_axis("list_offset_sigma_um", list_offset_sigma_um) ** 2
        self._prior = self._p.copy()
        self._t: float | None = None
        self._pending: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []
        self.n_accepted = 0
        self.n_rejected = 0
        self.n_readmitted = 0

    # -- state -----------------------------------------------------------------------------
    @property
    def time_s(self) -> float | None:
        """Get the time of the last measurement (s), None before the first."""
        return self._t

    @property
    def measurement_sigma_um(self) -> np.ndarray:
        """Get the (3,) standard deviation of one measured offset (µm): the listing error."""
        return np.sqrt(self._r)

    @property
    def velocity_um_per_s(self) -> np.ndarray:
        """Get the (3,) estimated drift velocity (µm/s)."""
        return self._x[:, 1].copy()

    @property
    def list_offset_um(self) -> np.ndarray:
        """Get the (3,) estimated offset shared by the listed positions (µm; zeros without)."""
        return self._x[:, 2].copy() if self._n == 3 else np.zeros(3)

    @property
    def list_offset_sigma_um(self) -> np.ndarray:
        """Get the (3,) standard deviation of the list offset (µm; zeros without)."""
        return np.sqrt(self._p[:, 2, 2]) if self._n == 3 else np.zeros(3)

    def _h(self, listed: bool, lag_s: float = 0.0) -> np.ndarray:
        """The measurement row: a listed emitter's offset is d + b, a direct one d; listed
        ``lag_s`` from the drift's reference time, d - v lag (the drift since its listing)."""
        h = np.zeros(self._n)
        h[0] = 1.0
        h[1] = -float(lag_s)
        if listed and self._n == 3:
            h[2] = 1.0
        return h

    @property
    def velocity_sigma_um_per_s(self) -> np.ndarray:
        """Get the (3,) standard deviation of the velocity estimate (µm/s)."""
        return np.sqrt(self._p[:, 1, 1])

    def _propagate(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        if self._t is None:
            return self._x.copy(), self._p.copy()
        dt = t_s - self._t
        f, q = _transition(dt, self._q_d, self._q_v, self._n)
        x = self._x @ f.T
        p = f @ self._p @ f.T + q
        return x, p

    def _check_time(self, t_s) -> float:
        t = float(t_s)
        if not np.isfinite(t):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        if self._t is not None and t < self._t:
            raise ValueError(f"t_s must not be before the last measurement ({self._t} s), "
                             f"got {t_s!r}")
        return t

    def predict(self, t_s: float) -> np.ndarray:
        """Return the (3,) predicted drift offset (µm) at time ``t_s`` (not before the last)."""
        x, _ = self._propagate(self._check_time(t_s))
        return x[:, 0].copy()

    def prediction_sigma_um(self, t_s: float) -> np.ndarray:
        """Return the (3,) standard deviation (µm) of the predicted drift at ``t_s``."""
        _, p = self._propagate(self._check_time(t_s))
        return np.sqrt(p[:, 0, 0])

    def start_sigma_um(self, t_s: float) -> np.ndarray:
        """Return the (3,) expected spread (µm) of a listed emitter around its corrected start.

        That is the prediction's uncertainty (drift and list offset) and the listing error in
        quadrature: compare with FiND's capture range to decide whether a search may be needed.
        """
        _, p = self._propagate(self._check_time(t_s))
        h = self._h(True)
        return np.sqrt(np.einsum("i,aij,j->a", h, p, h) + self._r)

    def covariance(self, t_s: float) -> np.ndarray:
        """Return the per-axis (3, 2, 2) covariance of (offset µm, velocity µm/s) at ``t_s``."""
        _, p = self._propagate(self._check_time(t_s))
        return p[:, :2, :2].copy()

    # -- measurements ----------------------------------------------------------------------
    def update(self, t_s: float, offset_um, *, ok: bool = True, sigma_um=None,
               direct: bool = False, lag_s: float = 0.0) -> DriftUpdate:
        """Take the offset ``f - p`` (µm, (3,)) measured at time ``t_s`` (s).

        ``ok=False`` records a focus that reported failure: nothing is learnt from it.
        ``sigma_um`` overrides ``measurement_sigma_um`` for this measurement (scalar or (3,)).
        ``direct``: the offset measures the drift itself, not a listed position's offset (an
        anchor, a reference emitter; without a list offset the two are the same). ``lag_s``:
        the position was listed this long after the drift's reference time (s; negative:
        before), so the offset measures the drift since then, ``d(t) - v lag`` (the drift
        being linear over the lag). Times must not decrease.
        """
        t = self._check_time(t_s)
        z = _validate.finite_array("offset_um", offset_um, (3,))
        r = self._r if sigma_um is None else _per_axis("sigma_um", sigma_um) ** 2
        if not ok:
            return DriftUpdate("ignored", math.nan, np.full(3, math.nan))
        lag = float(lag_s)
        if not math.isfinite(lag):
            raise ValueError(f"lag_s must be finite, got {lag_s!r}")
        h = self._h(not direct, lag)
        x, p = self._propagate(t)
        innov = z - x @ h
        s = np.einsum("i,aij,j->a", h, p, h) + r
        chi2 = float(np.sum(innov**2 / s))
        if chi2 <= self._gate:
            self._apply(t, x, p, z, r, h)
            self._pending.clear()
            self.n_accepted += 1
            return DriftUpdate("accepted", chi2, innov)
        self._pending.append((t, z, r, h))
        del self._pending[:-self._readmit_after]  # only the latest rejections can agree
        self.n_rejected += 1
        mode = self._pending_agree() if len(self._pending) >= self._readmit_after else None
        if mode is not None:
            self._reacquire(mode)
            self.n_readmitted += 1
            return DriftUpdate("readmitted", chi2, innov)
        return DriftUpdate("rejected", chi2, innov)

    def _apply(self, t: float, x: np.ndarray, p: np.ndarray, z: np.ndarray, r: np.ndarray,
               h: np.ndarray):
        ph = p @ h  # (3, n)
        s = ph @ h + r
        gain = ph / s[:, None]  # (3, n)
        self._x = x + gain * (z - x @ h)[:, None]
        ikh = np.eye(self._n)[None] - gain[:, :, None] * h[None, None, :]
        # Joseph form: stays symmetric positive definite
        self._p = ikh @ p @ ikh.transpose(0, 2, 1) + r[:, None, None] * (
            gain[:, :, None] * gain[:, None, :])
        self._t = t

    def _pending_agree(self) -> str | None:
        """Whether the recent rejections agree: "offset", "velocity" or None.

        "offset": they share one offset once the estimated velocity is taken out (a jump).
        "velocity": they lie on one straight line, the velocity estimate being wrong (e.g.
        after an early outlier was accepted). Both are chi-square tests of their scatter at
        ``gate_probability``.
        """
        from scipy import stats
        recent = self._pending[-self._readmit_after :]
        ts = np.array([t for t, _, _, _ in recent])
        lags = np.array([-h[1] for _, _, _, h in recent])  # a listed position's lag
        zs = np.array([z for _, z, _, _ in recent])
        w = 1.0 / np.array([r for _, _, r, _ in recent])
        dt = ts - ts[-1]
        # each offset is d(t_i) - v lag_i (+ b): with the estimated v, an offset at t_i
        shifted = zs - self._x[:, 1] * (dt - lags)[:, None]
        mean = np.sum(shifted * w, axis=0) / np.sum(w, axis=0)
        chi2 = float(np.sum((shifted - mean) ** 2 * w))
        n = len(recent)
        if chi2 <= float(stats.chi2.ppf(self._gate_probability, 3 * (n - 1))):
            return "offset"
        if n < 3 or np.ptp(ts) <= 0:
            return None
        chi2 = 0.0
        for k in range(3):  # weighted straight-line fit per axis (slope v over t_i - lag_i)
            a = np.column_stack([np.ones(n), dt - lags]) * np.sqrt(w[:, k])[:, None]
            coef, *_ = np.linalg.lstsq(a, zs[:, k] * np.sqrt(w[:, k]), rcond=None)
            chi2 += float(np.sum((a @ coef - zs[:, k] * np.sqrt(w[:, k])) ** 2))
        if chi2 <= float(stats.chi2.ppf(self._gate_probability, 3 * (n - 2))):
            return "velocity"
        return None

    def _reacquire(self, mode: str) -> None:
        """Re-initialise from the agreeing rejections.

        The offset's variance (and for ``mode="velocity"`` the velocity's too) is reset to the
        prior's and the rejected measurements are applied in order, so they alone fix the new
        offset (and velocity).
        """
        recent = self._pending[-self._readmit_after :]
        self._pending.clear()
        x = self._x.copy()
        t0, z0, _, h0 = recent[0]
        p = self._p.copy()
        p[:, 0, 0] = self._prior[:, 0, 0]
        p[:, 0, 1:] = p[:, 1:, 0] = 0.0
        if mode == "velocity":
            x[:, 1] = 0.0
            p[:, 1, 1] = self._prior[:, 1, 1]
        x[:, 0] = z0 - x[:, 1:] @ h0[1:]  # the velocity and the list offset kept
        self._x, self._p, self._t = x, p, t0
        for t, z, r, h in recent:
            xp, pp = self._propagate(t)
            self._apply(t, xp, pp, z, r, h)
        self.n_accepted += len(recent)
        self.n_rejected -= len(recent)
