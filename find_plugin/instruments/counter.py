"""The SR400 as a :class:`~find_plugin.instruments.interfaces.Counter` (counts, counts/s, s)."""

from __future__ import annotations

import numpy as np

from .sr400 import SR400, achieved_dwell


class SR400Counter:
    """Adapter from :class:`~find_plugin.instruments.sr400.SR400` to the ``Counter`` protocol.

    The instrument is expected to be connected (:meth:`SR400.connect`); pass ``connect=True``
    to do it here. The T preset is only re-sent when the achieved dwell changes. Rates are
    counts divided by the ACHIEVED dwell (one-significant-digit preset rule).

    :param instrument: a constructed :class:`SR400`.
    :param connect: send ``SW0`` and the standard counting configuration now.
    :param dwell_s: dwell (s) configured when ``connect`` is True.
    """

    def __init__(self, instrument: SR400, connect: bool = False, dwell_s: float = 0.01) -> None:
        self.instrument = instrument
        if connect:
            instrument.connect(dwell_s)

    def achieved_dwell_s(self, dwell_s: float) -> float:
        """Get the dwell (s) the SR400 really uses when ``dwell_s`` is asked for (no I/O)."""
        return achieved_dwell(dwell_s)

    def counts(self, dwell_s: float) -> int:
        """Measure the counts in one period of the achieved ``dwell_s`` (s)."""
        return self.instrument.count(dwell_s)

    def rate_cps(self, dwell_s: float) -> float:
        """Measure the count rate in counts/s over one period (counts / achieved dwell)."""
        return self.instrument.count(dwell_s) / achieved_dwell(dwell_s)

    def trace_cps(self, n_periods: int, dwell_s: float) -> np.ndarray:
        """Measure ``n_periods`` consecutive rates in counts/s (FA stream), each over the
        achieved ``dwell_s``; periods are separated by the SR400's dwell between (DT)."""
        counts = self.instrument.trace(n_periods, dwell_s)
        return counts.astype(float) / achieved_dwell(dwell_s)

    def close(self) -> None:
        """Stop counting and release the connection."""
        self.instrument.shutdown()
