"""Communication faults: one recovery attempt, then a clear error.

:class:`RecoveringStage` and :class:`RecoveringCounter` wrap a
:class:`~find_plugin.instruments.interfaces.Stage` / ``Counter``;
:func:`~.hardware.open_hardware` applies them, so every procedure talks through them. When a call
fails with a communication fault (no reply within the transport timeout, a garbled reply, a
spurious latched controller error, a lost link) the wrapper makes ONE recovery attempt and then
repeats the call once:

* stage (PI GCS): re-open a lost ``socket://`` connection, flush the input (and late bytes),
  ``ERR?`` (read and clear a latched error), re-read the position (``POS?``);
* counter (SR400): re-open a lost ``socket://`` connection, flush the input, ``SS`` (read and
  clear the status event bits).

If the recovery or the repeated call fails too, :class:`StageFault` / :class:`CounterFault` is
raised, naming the device, the operation, the first error and what the recovery saw. After a
failed recovery the wrapper is ``broken``: later calls are tried once, without a new recovery,
so a dead link ends a run quickly. Not communication faults, and passed through untouched:
refused moves (ValueError, :class:`~.safety.MotionRefused`) and detector faults (SR400 counter
overflow: :class:`~.safety.SafeCounter` turns it into a detector overload).

Time bounds: every exchange is bounded by the transport timeout (``open_hardware`` uses 0.2 s),
a driver call that times out costs two timeouts (the query and its ``ERR?``/``SS`` check), so a
call plus recovery plus retry stays under about 1 s; a re-connect is bounded by
``connect_timeout_s``. Times in s.
"""

from __future__ import annotations

import logging
import socket
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from ..instruments.interfaces import Counter, Stage

log = logging.getLogger(__name__)


class InstrumentFault(RuntimeError):
    """An instrument call failed, one recovery attempt was made, and it did not help.

    Attributes: ``device`` ("stage" / "counter"), ``operation`` (the call), ``first_error``
    (the exception of the first try), ``recovery`` (what the recovery did and saw) and
    ``final_error`` (the exception that ended it: of the recovery or of the repeated call).
    """

    def __init__(self, device: str, operation: str, first_error: BaseException,
                 recovery: str, final_error: BaseException | None) -> None:
        self.device = device
        self.operation = operation
        self.first_error = first_error
        self.recovery = recovery
        self.final_error = final_error
        tail = f"; then: {_describe(final_error)}" if final_error is not None else ""
        super().__init__(
            f"{device} {operation} failed after one recovery attempt: "
            f"{_describe(first_error)}; recovery: {recovery}{tail}")


class StageFault(InstrumentFault):
    """The stage controller could not be talked to (see :class:`InstrumentFault`)."""


class CounterFault(InstrumentFault):
    """The photon counter could not be talked to (see :class:`InstrumentFault`)."""


def _describe(exc: BaseException | None) -> str:
    if exc is None:
        return "-"
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


# -- what counts as a communication fault -------------------------------------------------------
def _gcs_error_types() -> tuple[type[BaseException], ...]:
    from ..instruments.pi_gcs import GCSError

    return (GCSError,)


def _counter_error_types() -> tuple[tuple[type[BaseException], ...], type[BaseException]]:
    from ..instruments.sr400 import CounterError, CounterOverflowError

    return (CounterError,), CounterOverflowError


def is_stage_comm_fault(exc: BaseException) -> bool:
    """Return whether ``exc`` from a stage call is a communication fault worth one recovery."""
    if isinstance(exc, ValueError):  # refused before anything was sent (limits, bad input)
        return False
    return isinstance(exc, (*_gcs_error_types(), TimeoutError, OSError))


def is_counter_comm_fault(exc: BaseException) -> bool:
    """Return whether ``exc`` from a counter call is a communication fault (not an overflow)."""
    errors, overflow = _counter_error_types()
    if isinstance(exc, overflow) or isinstance(exc, ValueError):
        return False
    return isinstance(exc, (*errors, TimeoutError, OSError))


def _link_lost(exc: BaseException) -> bool:
    """Return whether ``exc`` (or an exception it was raised from) is a lost connection."""
    seen = 0
    while exc is not None and seen < 5:
        if getattr(exc, "code", None) == -3:  # GCSConnectionError
            return True
        if isinstance(exc, OSError) and not isinstance(exc, TimeoutError):
            return True
        exc = exc.__cause__ or exc.__context__
        seen += 1
    return False


# -- the transport --------------------------------------------------------------------------------
class Link:
    """Transport-level recovery on a PyMeasure adapter: flush, drain late bytes, re-connect.

    Re-connecting is possible for a pyserial ``socket://`` connection (a SerialAdapter on a
    TCP link); other transports (RS-232, VISA, the in-process emulator adapter) report
    ``reconnectable`` False.
    """

    def __init__(self, adapter: Any, drain_s: float = 0.05, connect_timeout_s: float = 0.5,
                 flush_hook: Callable[[], object] | None = None) -> None:
        self.adapter = adapter
        self.drain_s = float(drain_s)
        self.connect_timeout_s = float(connect_timeout_s)
        self.flush_hook = flush_hook
        self.reconnects = 0

    @property
    def url(self) -> str | None:
        """Get the ``socket://host:port`` URL of the connection, None when not a TCP link."""
        port = getattr(getattr(self.adapter, "connection", None), "portstr", None)
        return port if isinstance(port, str) and port.startswith("socket://") else None

    @property
    def reconnectable(self) -> bool:
        """Get whether :meth:`reconnect` can re-open this link."""
        return self.url is not None

    def restore(self, exc: BaseException) -> list[str]:
        """Re-open the link if ``exc`` says it was lost (and it can be), then flush; return
        what was done, for the recovery report."""
        seen = []
        if _link_lost(exc) and self.reconnectable:
            self.reconnect()
            seen.append(f"re-opened {self.url}")
        self.flush()
        seen.append("flushed")
        return seen

    def flush(self) -> None:
        """Drop pending input now, wait ``drain_s`` for late bytes, and drop them too."""
        for k in range(2):
            if self.flush_hook is not None:
                self.flush_hook()
            try:
                self.adapter.flush_read_buffer()
            except Exception as exc:  # noqa: BLE001 - reported by the next exchange
                log.debug("flush_read_buffer failed: %s", exc)
            if k == 0 and self.drain_s > 0:
                time.sleep(self.drain_s)

    def reconnect(self) -> None:
        """Close the TCP connection and open a new one to the same address (at most
        ``connect_timeout_s`` to connect). Raises ConnectionError when that fails."""
        url = self.url
        if url is None:
            raise ConnectionError("this transport cannot be re-opened")
        conn = self.adapter.connection
        host, _, port = url[len("socket://"):].partition(":")
        old = getattr(conn, "_socket", None)
        if old is not None:
            try:
                old.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            old.close()
        try:
            sock = socket.create_connection((host, int(port.split("/")[0])),
                                            timeout=self.connect_timeout_s)
        except OSError as exc:
            conn._socket = None
            conn.is_open = False
            raise ConnectionError(f"could not re-open {url}: {exc}") from exc
        sock.setblocking(False)  # pyserial's socket:// handler works on a non-blocking socket
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn._socket = sock
        conn.is_open = True
        self.reconnects += 1
        log.warning("re-opened the connection %s", url)


def _adapter_of(instrument: Any) -> Any:
    return getattr(instrument, "adapter", None)


# -- the wrappers ---------------------------------------------------------------------------------
class _Recovering:
    """Shared call-recover-retry logic."""

    device = "instrument"
    fault_type: type[InstrumentFault] = InstrumentFault

    def __init__(self) -> None:
        self.recoveries = 0  # recovery attempts made
        self.recovered = 0  # of which the repeated call then succeeded
        self.broken: InstrumentFault | None = None
        # one line per recovery, for reports and tests (the latest 200: runs last for hours)
        self.events: deque[str] = deque(maxlen=200)

    def _is_fault(self, exc: BaseException) -> bool:  # pragma: no cover - abstract
        raise NotImplementedError

    def _recover(self, exc: BaseException) -> str:  # pragma: no cover - abstract
        raise NotImplementedError

    def _call(self, operation: str, fn: Callable[[], Any]) -> Any:
        try:
            result = fn()
            self.broken = None  # the link works (again)
            return result
        except Exception as first:  # noqa: BLE001 - classified just below
            if not self._is_fault(first):
                raise
            if self.broken is not None:  # no second recovery on a link already given up
                raise self.fault_type(self.device, operation, first,
                                      "not tried again (an earlier recovery failed)",
                                      None) from first
            error = first
        self.recoveries += 1
        log.warning("%s %s: %s; one recovery attempt", self.device, operation, _describe(error))
        try:
            seen = self._recover(error)
        except Exception as exc:  # noqa: BLE001 - any failure here ends the attempt
            fault = self.fault_type(self.device, operation, error, "failed", exc)
            return self._give_up(fault, exc)
        try:
            result = fn()
        except Exception as exc:  # noqa: BLE001
            if not self._is_fault(exc):
                raise
            fault = self.fault_type(self.device, operation, error, seen + ", repeated call", exc)
            return self._give_up(fault, exc)
        self.recovered += 1
        self.events.append(f"{operation}: {_describe(error)} -> recovered ({seen})")
        log.warning("%s %s recovered (%s)", self.device, operation, seen)
        return result

    def _give_up(self, fault: InstrumentFault, cause: BaseException):
        self.broken = fault
        self.events.append(f"{fault.operation}: gave up ({_describe(fault)})")
        log.error("%s", fault)
        raise fault from cause


class RecoveringStage(_Recovering):
    """A Stage whose every call gets one recovery attempt on a communication fault.

    ``stage``: the wrapped Stage; a :class:`~find_plugin.instruments.stage.GCSStage` (anything
    with ``controller.adapter``) gets the full GCS recovery (re-open, flush, ``ERR?``,
    ``POS?``), any other stage only the position re-read. Other attributes (``controller``,
    ``enable_servo`` ...) are those of the wrapped stage.
    """

    device = "stage"
    fault_type = StageFault

    def __init__(self, stage: Stage, drain_s: float = 0.05, connect_timeout_s: float = 0.5
                 ) -> None:
        super().__init__()
        self.stage = stage
        controller = getattr(stage, "controller", None)
        adapter = _adapter_of(controller)
        self.link = (Link(adapter, drain_s, connect_timeout_s,
                          flush_hook=getattr(controller, "flush_input", None))
                     if adapter is not None else None)

    def __getattr__(self, name: str) -> Any:
        if name == "stage":
            raise AttributeError(name)
        return getattr(self.stage, name)

    def _is_fault(self, exc: BaseException) -> bool:
        return is_stage_comm_fault(exc)

    def _recover(self, exc: BaseException) -> str:
        seen = []
        lock = getattr(getattr(self.stage, "controller", None), "lock", None)
        if lock is not None:
            lock.acquire()
        try:
            if self.link is not None:
                seen += self.link.restore(exc)
                controller = self.stage.controller
                code = int(controller.error)  # ERR?: read and clear
                seen.append(f"ERR? {code}")
            p = np.asarray(self.stage.position_um(), dtype=float)
            seen.append("POS? (" + ", ".join(f"{v:.4f}" for v in p) + ") µm")
        finally:
            if lock is not None:
                lock.release()
        return ", ".join(seen)

    # -- Stage protocol ---------------------------------------------------------------------
    def position_um(self) -> np.ndarray:
        """Measure the (x, y, z) sensor position in µm."""
        return self._call("position read (POS?)", self.stage.position_um)

    def target_um(self) -> np.ndarray:
        """Get the last commanded (x, y, z) target in µm."""
        return self._call("target read (MOV?)", self.stage.target_um)

    def limits_um(self) -> tuple[np.ndarray, np.ndarray]:
        """Get the (lower, upper) travel limits in µm."""
        return self._call("travel limits read", self.stage.limits_um)

    def move_to_um(self, position_um) -> None:
        """Set an absolute move (µm); an absolute target is safe to send again after a fault."""
        target = np.asarray(position_um, dtype=float).copy()
        self._call("move (MOV)", lambda: self.stage.move_to_um(target))

    def wait_on_target(self, timeout_s: float, should_stop: Callable[[], bool] | None = None
                       ) -> bool:
        """Wait until on target (see Stage.wait_on_target)."""
        return self._call("on-target wait (ONT?)",
                          lambda: self.stage.wait_on_target(timeout_s, should_stop))

    def servo_on(self) -> bool:
        """Get whether closed-loop servo is on for all three axes."""
        return self._call("servo read (SVO?)", self.stage.servo_on)

    def halt(self) -> None:
        """Stop all motion now (the stage holds where it is)."""
        self._call("halt (HLT)", self.stage.halt)

    def close(self) -> None:
        """Release the connection (no recovery)."""
        self.stage.close()


class RecoveringCounter(_Recovering):
    """A Counter whose every measurement gets one recovery attempt on a communication fault.

    ``counter``: the wrapped Counter; an :class:`~find_plugin.instruments.counter.SR400Counter`
    (anything with ``instrument.adapter``) gets the SR400 recovery (re-open, flush, ``SS``).
    An SR400 counter overflow is not a communication fault and passes through.
    """

    device = "counter"
    fault_type = CounterFault

    def __init__(self, counter: Counter, drain_s: float = 0.05, connect_timeout_s: float = 0.5
                 ) -> None:
        super().__init__()
        self.counter = counter
        adapter = _adapter_of(getattr(counter, "instrument", None))
        self.link = Link(adapter, drain_s, connect_timeout_s) if adapter is not None else None

    def __getattr__(self, name: str) -> Any:
        if name == "counter":
            raise AttributeError(name)
        return getattr(self.counter, name)

    def _is_fault(self, exc: BaseException) -> bool:
        return is_counter_comm_fault(exc)

    def _recover(self, exc: BaseException) -> str:
        seen = []
        if self.link is not None:
            seen += self.link.restore(exc)
            status = self.counter.instrument.status  # SS: read and clear the event bits
            seen.append(f"SS {int(status)}")
        return ", ".join(seen) or "nothing to do"

    # -- Counter protocol -------------------------------------------------------------------
    def rate_cps(self, dwell_s: float) -> float:
        """Measure the count rate in counts/s over one dwell of ``dwell_s`` s."""
        return self._call("count", lambda: self.counter.rate_cps(dwell_s))

    def counts(self, dwell_s: float) -> int:
        """Measure the counts collected in one dwell of ``dwell_s`` s."""
        return self._call("count", lambda: self.counter.counts(dwell_s))

    def trace_cps(self, n_periods: int, dwell_s: float) -> np.ndarray:
        """Measure ``n_periods`` consecutive rates in counts/s (the whole trace is repeated
        after a recovery)."""
        return self._call("trace", lambda: self.counter.trace_cps(n_periods, dwell_s))

    def achieved_dwell_s(self, dwell_s: float) -> float:
        """Get the dwell (s) the hardware will really use (no I/O)."""
        return self.counter.achieved_dwell_s(dwell_s)

    def close(self) -> None:
        """Release the connection (no recovery)."""
        self.counter.close()
