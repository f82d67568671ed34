"""The SR400 as a :class:`~find_plugin.instruments.interfaces.Counter` (counts, counts/s, s).

:func:`open_sr400_counter` opens one from an address and checks that an SR400 answers (the
backend registry's counter opener; a device that closes the link at once is reported busy, and
the status and command-error bits an earlier session left set are read and cleared first, see
:meth:`~.sr400.SR400.connect`); :meth:`SR400Counter.recover` is the SR400 recovery a generic
recovery layer calls after a communication fault.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from pymeasure.adapters import Adapter

from . import transport
from .errors import OpenFailed
from .sr400 import SR400, CounterError, achieved_dwell, open_sr400
from .transport import Link, LinkWrapper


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
        #: transport-level recovery (flush, re-open a lost TCP link) used by :meth:`recover`
        self.link = Link(instrument.adapter)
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

    def recover(self, error: BaseException) -> str:
        """Recover from a communication fault ``error``: re-open a lost TCP link, flush the
        input and read the status byte (``SS``, which clears its event bits). Returns what was
        done and seen; raises if that fails too."""
        seen = self.link.restore(error)
        seen.append(f"SS {int(self.instrument.status)}")
        return ", ".join(seen)


def open_sr400_counter(address: str, *, timeout_s: float = 0.2,
                       wrap_link: LinkWrapper | None = None, timeout_margin_s: float = 0.5,
                       **kwargs) -> SR400Counter:
    """Open an SR400Counter at ``address`` (see :func:`~.sr400.open_sr400`), configure counting
    and check that an SR400 answers; raises :class:`~.errors.OpenFailed` naming the cause."""
    sr400 = open_sr400(address, timeout_s=timeout_s, wrap_link=wrap_link,
                       timeout_margin_s=timeout_margin_s, **kwargs)
    try:
        return SR400Counter(sr400, connect=True)
    except CounterError as exc:
        busy = transport.peer_closed(sr400.adapter)
        sr400.adapter.close()
        if busy:
            raise OpenFailed(address, transport.busy_cause(address),
                             transport.BUSY_HINT) from exc
        raise OpenFailed(address, f"no valid reply from {address} to the SR400's status query "
                         f"(SS): not an SR400 ({exc})",
                         "is this the counter's address (and not the stage's)?") from exc
    except BaseException:
        sr400.adapter.close()
        raise


def sr400_counter_on(adapter: Adapter, *, name: str = "SRS SR400 photon counter",
                     dwell_s: float = 0.01, sleep: Callable[[float], None] | None = None,
                     monotonic: Callable[[], float] | None = None,
                     timeout_margin_s: float = 0.5) -> SR400Counter:
    """Return a connected SR400Counter on an already open PyMeasure ``adapter``."""
    clock = {k: v for k, v in (("sleep", sleep), ("monotonic", monotonic)) if v is not None}
    sr400 = SR400(adapter, name=name, timeout_margin_s=timeout_margin_s, **clock)
    return SR400Counter(sr400, connect=True, dwell_s=dwell_s)
