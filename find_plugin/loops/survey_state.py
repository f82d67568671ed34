"""Drift following for a survey: what the survey learns about the sample drift as it goes.

Each focused emitter measures the offset between where it was listed and where FiND found it;
:class:`DriftFollower` feeds those offsets to the core :class:`~find_plugin.core.survey.drift.
DriftTracker` (a Kalman filter of drift offset and velocity per axis, with an outlier gate
against a wrong emitter or a failed focus) and predicts the correction to add to the next
emitter's listed position.

Listing times. A list from a coarse scan was not made at one instant: the scan passed each
candidate at its own time ``t_l`` (the drift during a 40 x 40 µm scan is over a µm). The
follower tracks the drift ``A(t)`` accumulated since the reference time ``t_ref`` (the latest
listing time: the end of the scan, or the survey's start for a list without times), so a
candidate listed at ``t_l`` is offset at time ``t`` by ``A(t) - A(t_l)``, with ``A(t_l)``
taken as ``v * (t_l - t_ref)``, ``v`` the drift velocity (the random walk over a scan's few
minutes is a few tens of nm). A measured offset ``f - p`` is therefore a measurement of
``A(t) - v (t_l - t_ref)`` (the tracker's ``lag_s``: linear in its state, so that the velocity's
error is in the covariance, not taken as known), and the correction for a start is
``A(t) - A(t_l)`` from the estimates, with the standard deviation of that difference.

Drift, not depth: the listed positions share an offset ``b`` from where the emitters are (a
coarse scan lists every emitter at the scan plane's z, the emitters sit at their own depths
around a mean depth off that plane). The tracker keeps ``b`` as its own constant state (the
core's ``list_offset_sigma_um``): the offsets' common part goes to ``b``, only their change
over time to the drift, so the emitters' depths are not taken for a z drift. A start is
corrected by ``A(t) - A(t_l) + b``; the rows record the drift ``A(t) - A(t_l)`` with its
standard deviation.

Reference emitter (the option Qudi's POI manager offers): every ``interval_s`` the survey
re-focuses one reference emitter; its displacement since it was first focused, plus the drift
estimated then, is a measurement of ``A(t)`` whose error is the focus error (a fraction of a
sigma) instead of a listing error.

Positions in µm, times in s (on the survey's clock).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from ..core.survey.drift import DriftTracker, DriftUpdate


@dataclass
class ReferenceEmitter:
    """The reference emitter of a survey: its focused position ``focused_um`` (µm) at
    ``time_s`` (s) when the drift since the reference time was ``drift_um`` (µm), known to
    ``drift_sigma_um`` (µm, per axis)."""

    name: str
    focused_um: np.ndarray
    time_s: float
    drift_um: np.ndarray
    drift_sigma_um: np.ndarray
    last_check_s: float


class DriftFollower:
    """Predict the drift correction of each start from the offsets focusing reveals.

    ``tracker``: the core tracker (default :class:`DriftTracker` with its defaults: a listing
    error of one PSF sigma); ``enabled``: False still records nothing and corrects nothing (the
    survey without drift following); ``reference_time_s``: ``t_ref`` (s, see the module
    docstring); ``focus_sigma_um``: the per-axis error (µm) of one focused position, used for
    reference-emitter measurements; ``anchor``: tell the tracker that the drift at the reference
    time is zero (it is, by definition of ``A``), so that the first emitters' listing errors are
    not taken for drift; the velocity prior still lets an old list's offset be learnt (or, far
    off, re-acquired by the tracker's gate as a jump).
    """

    #: the latest tracker verdicts kept (:attr:`updates`): the tracker itself needs none (its
    #: state, and the last ``readmit_after`` rejections it keeps), the rows record each
    #: emitter's drift and the log each rejection as they happen; these are for inspection
    UPDATES_KEPT = 100
    #: how exactly the anchor pins ``A(t_ref) = 0`` (µm)
    ANCHOR_SIGMA_UM = 1e-3
    #: the prior standard deviation (µm, x y z) of the list's common offset ``b``: laterally a
    #: list made on this stage is where the stage put it (an old list's offset is learnt as
    #: drift, or re-acquired as a jump); in z the emitters' mean depth off a scan plane
    LIST_OFFSET_SIGMA_UM = (0.1, 0.1, 0.5)

    def __init__(self, tracker: DriftTracker | None = None, *, enabled: bool = True,
                 reference_time_s: float = 0.0, focus_sigma_um=(0.03, 0.025, 0.09),
                 anchor: bool = True) -> None:
        self.tracker = tracker if tracker is not None else DriftTracker(
            list_offset_sigma_um=self.LIST_OFFSET_SIGMA_UM)
        self.enabled = bool(enabled)
        t_ref = float(reference_time_s)
        if not math.isfinite(t_ref):
            raise ValueError(f"reference_time_s must be finite, got {reference_time_s!r}")
        self.reference_time_s = t_ref
        self.focus_sigma_um = np.broadcast_to(np.asarray(focus_sigma_um, dtype=float),
                                              (3,)).copy()
        if not np.all(np.isfinite(self.focus_sigma_um)) or np.any(self.focus_sigma_um <= 0):
            raise ValueError(f"focus_sigma_um must be > 0 µm, got {focus_sigma_um!r}")
        self.reference: ReferenceEmitter | None = None
        self._updates: deque[DriftUpdate] = deque(maxlen=self.UPDATES_KEPT)
        if anchor and self.enabled and self.tracker.time_s is None:
            self.tracker.update(t_ref, np.zeros(3), sigma_um=self.ANCHOR_SIGMA_UM, direct=True)

    @property
    def updates(self) -> list[DriftUpdate]:
        """Get the latest tracker verdicts, oldest first (at most :attr:`UPDATES_KEPT`; the
        tracker's ``n_accepted``, ``n_rejected`` and ``n_readmitted`` count them all)."""
        return list(self._updates)

    # -- predictions -------------------------------------------------------------------------
    def _now(self, t_s: float) -> float:
        """``t_s``, not before the tracker's last measurement (its predictions go forward)."""
        last = self.tracker.time_s
        return float(t_s) if last is None else max(float(t_s), last)

    def drift_at_listing_um(self, listed_time_s: float | None) -> np.ndarray:
        """Return ``A(t_l)`` (µm): the drift accumulated from the reference time to the listing
        time, from the estimated velocity (zero for ``None``: listed at the reference time)."""
        return self.tracker.velocity_um_per_s * self._lag_s(listed_time_s)

    def _lag_s(self, listed_time_s: float | None) -> float:
        """``t_l - t_ref`` (s; 0 for ``None``: listed at the reference time)."""
        if listed_time_s is None or not math.isfinite(float(listed_time_s)):
            return 0.0
        return float(listed_time_s) - self.reference_time_s

    def drift_um(self, t_s: float) -> np.ndarray:
        """Return the estimated drift ``A(t)`` (µm) since the reference time."""
        if self.tracker.time_s is None:
            return np.zeros(3)
        return self.tracker.predict(self._now(t_s))

    def drift_since_listing_um(self, t_s: float, listed_time_s: float | None = None
                               ) -> np.ndarray:
        """Return the (3,) estimated drift (µm) from ``listed_time_s`` to ``t_s``:
        ``A(t) - A(t_l)`` (zeros when not enabled or before any measurement)."""
        if not self.enabled or self.tracker.time_s is None:
            return np.zeros(3)
        return self.drift_um(t_s) - self.drift_at_listing_um(listed_time_s)

    def drift_sd_um(self, t_s: float) -> np.ndarray:
        """Return the (3,) standard deviation (µm) of the estimated drift at ``t_s`` (NaN when
        not enabled)."""
        if not self.enabled or self.tracker.time_s is None:
            return np.full(3, np.nan)
        return self.tracker.prediction_sigma_um(self._now(t_s))

    def drift_since_listing_sd_um(self, t_s: float, listed_time_s: float | None = None
                                  ) -> np.ndarray:
        """Return the (3,) standard deviation (µm) of :meth:`drift_since_listing_um`: the
        drift ``A(t)`` and ``A(t_l) = v (t_l - t_ref)`` share the state's errors, so its
        variance is ``P_dd - 2 tau P_dv + tau^2 P_vv`` with ``tau = t_l - t_ref`` (NaN when not
        enabled)."""
        if not self.enabled or self.tracker.time_s is None:
            return np.full(3, np.nan)
        cov = self.tracker.covariance(self._now(t_s))
        tau = self._lag_s(listed_time_s)
        var = cov[:, 0, 0] - 2.0 * tau * cov[:, 0, 1] + tau**2 * cov[:, 1, 1]
        return np.sqrt(np.maximum(var, 0.0))

    @property
    def list_offset_um(self) -> np.ndarray:
        """Get the (3,) estimated offset ``b`` (µm) shared by the listed positions."""
        return self.tracker.list_offset_um if self.enabled else np.zeros(3)

    def correction_um(self, t_s: float, listed_time_s: float | None = None) -> np.ndarray:
        """Return the (3,) correction (µm) to add at time ``t_s`` to a position listed at
        ``listed_time_s``: ``A(t) - A(t_l) + b`` (zeros when not enabled or before any
        measurement)."""
        if not self.enabled or self.tracker.time_s is None:
            return np.zeros(3)
        return self.drift_since_listing_um(t_s, listed_time_s) + self.list_offset_um

    def start_sigma_um(self, t_s: float) -> np.ndarray:
        """Return the expected spread (µm, per axis) of an emitter around its corrected start:
        the listing error and the drift prediction's (only the listing error when drift
        following is off or before any measurement: no drift is assumed then)."""
        if not self.enabled or self.tracker.time_s is None:
            return self.tracker.measurement_sigma_um
        return self.tracker.start_sigma_um(self._now(t_s))

    # -- measurements ------------------------------------------------------------------------
    def observe(self, t_s: float, listed_um, focused_um, listed_time_s: float | None = None,
                *, ok: bool = True, sigma_um=None) -> DriftUpdate | None:
        """Take one emitter's listed (µm) and focused (µm) positions at time ``t_s`` (s);
        ``ok=False`` (a failed focus) teaches nothing. Returns the tracker's verdict, or None
        when drift following is off."""
        if not self.enabled:
            return None
        offset = np.asarray(focused_um, dtype=float) - np.asarray(listed_um, dtype=float)
        if not np.all(np.isfinite(offset)):
            ok, offset = False, np.zeros(3)
        update = self.tracker.update(self._now(t_s), offset, ok=ok, sigma_um=sigma_um,
                                     lag_s=self._lag_s(listed_time_s))
        self._updates.append(update)
        return update

    # -- reference emitter -------------------------------------------------------------------
    def set_reference(self, name: str, t_s: float, focused_um) -> None:
        """Make ``name``, focused at ``focused_um`` (µm) at ``t_s`` (s, after its offset was
        observed), the reference emitter."""
        t = self._now(t_s)
        drift = self.drift_um(t)
        sd = (np.sqrt(self.tracker.covariance(t)[:, 0, 0]) if self.tracker.time_s is not None
              else np.full(3, np.inf))
        self.reference = ReferenceEmitter(name, np.asarray(focused_um, dtype=float).copy(), t,
                                          drift, sd, t)

    def reference_due(self, t_s: float, interval_s: float | None) -> bool:
        """Return whether the reference emitter should be re-focused at ``t_s`` (s)."""
        ref = self.reference
        return (self.enabled and ref is not None and interval_s is not None
                and float(t_s) - ref.last_check_s >= float(interval_s))

    def reference_start_um(self, t_s: float) -> np.ndarray:
        """Return where to re-focus the reference emitter at ``t_s`` (µm)."""
        ref = self.reference
        assert ref is not None
        return ref.focused_um + self.drift_um(t_s) - ref.drift_um

    def observe_reference(self, t_s: float, focused_um, *, ok: bool = True
                          ) -> DriftUpdate | None:
        """Take the reference emitter's new focused position (µm) at ``t_s`` (s)."""
        ref = self.reference
        if ref is None or not self.enabled:
            return None
        ref.last_check_s = float(t_s)
        offset = ref.drift_um + np.asarray(focused_um, dtype=float) - ref.focused_um
        sigma = np.sqrt(ref.drift_sigma_um**2 + 2.0 * self.focus_sigma_um**2)
        if not np.all(np.isfinite(offset)) or not np.all(np.isfinite(sigma)):
            ok, offset, sigma = False, np.zeros(3), None
        update = self.tracker.update(self._now(t_s), offset, ok=ok, sigma_um=sigma,
                                     direct=True)
        self._updates.append(update)
        return update
