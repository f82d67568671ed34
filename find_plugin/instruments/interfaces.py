"""The two small interfaces the procedures use: a 3-axis stage and a photon counter.

Procedures talk only to these protocols, so that other backends (NI-DAQmx counter input, a
Swabian Time Tagger, another stage controller) can be added without touching a procedure (see
:mod:`~.backends`). Positions are in µm, rates in counts/s, times in s.

What a generic recovery layer needs from a backend:

- errors from :mod:`~.errors`: :class:`~.errors.CommunicationError` (worth one recovery
  attempt; :class:`~.errors.LinkLost` for a lost connection) and, from counters,
  :class:`~.errors.DetectorOverflow` (never retried); ``ValueError`` for a refused request;
- optionally ``recover(error) -> str``: mend the link after a communication fault (flush,
  read and clear latched errors, re-open) and say what was done. Without it the recovery layer
  only re-reads the stage position.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Stage(Protocol):
    """A closed-loop XYZ stage, positions in µm in the order (x, y, z)."""

    def position_um(self) -> np.ndarray:
        """Measure the (x, y, z) sensor position in µm."""

    def target_um(self) -> np.ndarray:
        """Get the last commanded (x, y, z) target in µm."""

    def limits_um(self) -> tuple[np.ndarray, np.ndarray]:
        """Get the (lower, upper) travel limits in µm per axis, each as (x, y, z)."""

    def move_to_um(self, position_um: np.ndarray) -> None:
        """Set a simultaneous absolute move of all three axes (µm). Raises on a refused move."""

    def wait_on_target(self, timeout_s: float, should_stop: Callable[[], bool] | None = None
                       ) -> bool:
        """Wait until every axis is on target; False on timeout or when ``should_stop()``."""

    def servo_on(self) -> bool:
        """Get whether closed-loop servo is on for all three axes."""

    def halt(self) -> None:
        """Stop all motion now (the stage holds where it is)."""

    def close(self) -> None:
        """Release the connection."""


@runtime_checkable
class Counter(Protocol):
    """A photon counter integrating detector pulses over a dwell."""

    def rate_cps(self, dwell_s: float) -> float:
        """Measure the count rate in counts/s over one dwell of ``dwell_s`` s."""

    def counts(self, dwell_s: float) -> int:
        """Measure the counts collected in one dwell of ``dwell_s`` s."""

    def trace_cps(self, n_periods: int, dwell_s: float) -> np.ndarray:
        """Measure ``n_periods`` consecutive rates in counts/s, each over ``dwell_s`` s."""

    def achieved_dwell_s(self, dwell_s: float) -> float:
        """Get the dwell (s) the hardware will really use when ``dwell_s`` is asked for."""

    def close(self) -> None:
        """Release the connection."""
