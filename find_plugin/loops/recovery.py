"""Communication faults: one recovery attempt, then a clear error. Names no device.

:class:`RecoveringStage` and :class:`RecoveringCounter` wrap a
:class:`~find_plugin.instruments.interfaces.Stage` / ``Counter``;
:func:`~find_plugin.hardware.open_hardware` applies them, so every procedure talks through them.
When a call fails with a communication fault (a
:class:`~find_plugin.instruments.errors.CommunicationError` such as no reply within the transport
timeout, a garbled reply, a spurious latched controller error or a lost link; or a bare
``TimeoutError``/``OSError``) the wrapper makes ONE recovery attempt — the backend's own
``recover(error)`` (e.g. re-open a lost TCP link, flush, read and clear latched errors), or, for
a stage without one, a position re-read — and then repeats the call once.

If the recovery or the repeated call fails too, :class:`StageFault` / :class:`CounterFault` is
raised, naming the device, the operation, the first error and what the recovery saw. After a
failed recovery the wrapper is ``broken``: later calls are tried once, without a new recovery,
so a dead link ends a run quickly. Not communication faults, and passed through untouched:
refused requests (ValueError, e.g. :class:`~.safety.MotionRefused`) and detector overflows
(:class:`~find_plugin.instruments.errors.DetectorOverflow`; :class:`~.safety.SafeCounter` turns
them into a detector overload).

Time bounds: every exchange is bounded by the transport timeout (0.2 s by default), a driver call
that times out costs two timeouts (the query and its error check), so a call plus recovery plus
retry stays under about 1 s. Times in s.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from ..instruments.errors import CommunicationError, DetectorOverflow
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


def is_comm_fault(exc: BaseException) -> bool:
    """Return whether ``exc`` from an instrument call is a communication fault worth one
    recovery (not a refused request, not a detector overflow)."""
    if isinstance(exc, (ValueError, DetectorOverflow)):
        return False
    return isinstance(exc, (CommunicationError, TimeoutError, OSError))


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

    def _recover(self, exc: BaseException) -> str:  # pragma: no cover - abstract
        raise NotImplementedError

    def _call(self, operation: str, fn: Callable[[], Any]) -> Any:
        try:
            result = fn()
            self.broken = None  # the link works (again)
            return result
        except Exception as first:  # noqa: BLE001 - classified just below
            if not is_comm_fault(first):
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
            if not is_comm_fault(exc):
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

    ``stage``: the wrapped Stage; its ``recover(error)`` mends the link when it has one,
    otherwise the recovery only re-reads the position. Other attributes (``controller``,
    ``enable_servo``, ``link`` ...) are those of the wrapped stage.
    """

    device = "stage"
    fault_type = StageFault

    def __init__(self, stage: Stage) -> None:
        super().__init__()
        self.stage = stage

    def __getattr__(self, name: str) -> Any:
        if name == "stage":
            raise AttributeError(name)
        return getattr(self.stage, name)

    def _recover(self, exc: BaseException) -> str:
        recover = getattr(self.stage, "recover", None)
        if recover is not None:
            return str(recover(exc))
        p = np.asarray(self.stage.position_um(), dtype=float)
        return "POS? (" + ", ".join(f"{v:.4f}" for v in p) + ") µm"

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

    ``counter``: the wrapped Counter; its ``recover(error)`` mends the link when it has one. A
    detector overflow is not a communication fault and passes through.
    """

    device = "counter"
    fault_type = CounterFault

    def __init__(self, counter: Counter) -> None:
        super().__init__()
        self.counter = counter

    def __getattr__(self, name: str) -> Any:
        if name == "counter":
            raise AttributeError(name)
        return getattr(self.counter, name)

    def _recover(self, exc: BaseException) -> str:
        recover = getattr(self.counter, "recover", None)
        return str(recover(exc)) if recover is not None else "nothing to do"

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
