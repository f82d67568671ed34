"""The drift velocity a tracking run measures: a least-squares line through its recent positions.

:class:`DriftVelocity` keeps the focus positions (µm) of the last ``window_s`` seconds and
returns the slope of position against time per axis (µm/s). Tracking uses it to move a re-focus
on by the drift since the emitter was last seen. Not to be confused with the survey's
:class:`~find_plugin.core.survey.drift.DriftTracker` (a Kalman filter on the offsets between
listed and focused positions) nor the simulator's true drift (:class:`find_plugin.sim.drift.Drift`).
Memory is bounded by the window.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class DriftVelocity:
    """Least-squares drift velocity (µm/s) over a sliding time window of positions."""

    def __init__(self, window_s: float = 30.0) -> None:
        if not window_s > 0:
            raise ValueError(f"velocity_window_s must be > 0 s, got {window_s!r}")
        self.window_s = float(window_s)
        self._t: deque[float] = deque()
        self._p: deque[np.ndarray] = deque()

    def add(self, t_s: float, position_um) -> np.ndarray:
        """Add a sample and return the current (3,) velocity estimate in µm/s (0 if < 3)."""
        self._t.append(float(t_s))
        self._p.append(np.asarray(position_um, dtype=float))
        while self._t and self._t[0] < t_s - self.window_s:
            self._t.popleft()
            self._p.popleft()
        return self.velocity()

    def velocity(self) -> np.ndarray:
        """Return the slope of position vs time per axis (µm/s)."""
        if len(self._t) < 3:
            return np.zeros(3)
        t = np.asarray(self._t)
        t = t - t.mean()
        denom = float(t @ t)
        if denom <= 0:
            return np.zeros(3)
        p = np.asarray(self._p)
        return (t @ (p - p.mean(axis=0))) / denom
