"""Clocks for the simulator: simulated time (default) or real time.

Every emulator and the sample model read time from one shared clock, so that a stage that
settles, a counter that integrates over its dwell and an emitter that drifts all agree.
Times are in seconds.
"""

from __future__ import annotations

import threading
import time


class SimClock:
    """Simulated time in s. ``sleep`` advances the clock instantly, so runs are much faster than
    real time while every duration (settle, dwell, drift) is still accounted for."""

    realtime = False

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)
        self._lock = threading.Lock()

    def now(self) -> float:
        """Return the current simulated time in s."""
        with self._lock:
            return self._t

    def sleep(self, duration_s: float) -> None:
        """Advance simulated time by ``duration_s`` (s) without waiting."""
        self.advance(duration_s)

    def advance(self, duration_s: float) -> None:
        """Advance simulated time by ``duration_s`` (s); negative durations are ignored."""
        if duration_s > 0:
            with self._lock:
                self._t += float(duration_s)


class RealClock:
    """Wall-clock time in s since construction (for a live GUI demo)."""

    realtime = True

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        """Return seconds elapsed since the clock was made."""
        return time.monotonic() - self._t0

    def sleep(self, duration_s: float) -> None:
        """Sleep for ``duration_s`` (s) of real time."""
        if duration_s > 0:
            time.sleep(duration_s)

    def advance(self, duration_s: float) -> None:
        """Real time cannot be advanced; waits instead."""
        self.sleep(duration_s)


Clock = SimClock | RealClock
