"""Clocks for the simulator: simulated time (default) or real time.

Every emulator and the sample model read time from one shared clock, so that a stage that
settles, a counter that integrates over its dwell and an emitter that drifts all agree.
Times are in seconds.
"""

from __future__ import annotations

import threading
import time

#: Wall time (s) between the short GIL yields of a simulated clock's sleep.
YIELD_EVERY_S = 2e-3


class SimClock:
    """Simulated time in s. ``sleep`` advances the clock instantly, so runs are much faster than
    real time while every duration (settle, dwell, drift) is still accounted for."""

    realtime = False

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)
        self._lock = threading.Lock()
        self._last_yield = time.monotonic()

    def now(self) -> float:
        """Return the current simulated time in s."""
        with self._lock:
            return self._t

    def sleep(self, duration_s: float) -> None:
        """Advance simulated time by ``duration_s`` (s) without waiting.

        Every couple of ms of wall time it still yields the interpreter for an instant
        (``time.sleep(0)``): a simulated run polling the stage would otherwise hold the GIL so
        tightly that a GUI thread in the same process (PyMeasure's window re-reading the CSV)
        is starved and the window freezes.
        """
        self.advance(duration_s)
        now = time.monotonic()
        if now - self._last_yield > YIELD_EVERY_S:
            self._last_yield = now
            time.sleep(0)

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
