"""Opening the hardware of a run in one place: the simulator (default) or real addresses.

``open_hardware("simulated", "simulated", scenario, seed)`` builds a
:class:`~find_plugin.sim.microscope.SimulatedMicroscope` and talks to its emulators through the
real drivers over the in-process PyMeasure adapter, so every byte a real instrument would see is
exchanged. Any other address is opened by the backend registered for its scheme
(:mod:`find_plugin.instruments.backends`). Addresses are validated before anything is opened,
and nothing moves here.

Both instruments are returned wrapped in :class:`~find_plugin.loops.recovery.RecoveringStage` /
:class:`~find_plugin.loops.recovery.RecoveringCounter` (one recovery attempt on a communication
fault, then a clear error), and every read is bounded by ``timeout_s`` (default
:data:`~find_plugin.instruments.backends.DEFAULT_TIMEOUT_S`), so that no call blocks a
procedure's ``should_stop()`` polling for more than about a second. Times in s.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

from .instruments import backends
from .instruments.errors import OpenFailed
from .instruments.interfaces import Counter, Stage
from .instruments.transport import ADDRESS_FORMS, AddressError, LinkWrapper
from .loops.recovery import RecoveringCounter, RecoveringStage

log = logging.getLogger(__name__)

SIMULATED = "simulated"
DEFAULT_TIMEOUT_S = backends.DEFAULT_TIMEOUT_S


class HardwareError(ValueError):
    """A hardware address is malformed or the hardware could not be opened (names which)."""


class OpenError(HardwareError):
    """The ``role`` ("stage" or "counter") at ``address`` could not be opened.

    ``cause`` says why in one line (connection refused, no reply to ``*IDN?``, ...) and ``hint``
    what to try; the message is ``"<role> <address>: <cause>; <hint>"``.
    """

    def __init__(self, role: str, address: str, cause: str, hint: str = "") -> None:
        self.role = role
        self.address = address
        self.cause = cause
        self.hint = hint
        super().__init__(f"{role} {address}: {cause}" + (f"; {hint}" if hint else ""))


def _open_one(role: str, address: str, **options: Any) -> Any:
    """Open the ``role`` at ``address`` with its backend; OpenError naming the cause."""
    opener = backends.open_stage if role == "stage" else backends.open_counter
    try:
        return opener(address, **options)
    except OpenFailed as exc:
        raise OpenError(role, address, exc.cause, exc.hint) from exc
    except Exception as exc:  # noqa: BLE001 - a backend's own error: still one line
        text = " ".join(str(exc).split()) or type(exc).__name__
        raise OpenError(role, address, f"cannot open it ({type(exc).__name__}: {text})",
                        f"is this the {role}'s address?") from exc


def check_address(argument: str, address: str, role: str = "stage") -> str:
    """Return ``address`` stripped if it is "simulated" or an address a ``role`` backend opens.

    Raises HardwareError naming ``argument`` and the accepted forms otherwise (no I/O).
    """
    if not isinstance(address, str) or not address.strip():
        raise HardwareError(f"{argument} must be 'simulated' or an address, got {address!r}")
    value = address.strip()
    if value.lower() == SIMULATED:
        return SIMULATED
    try:
        backends.backend_for(role, value)
    except AddressError:
        raise HardwareError(f"{argument} {address!r} is not 'simulated', "
                            f"{ADDRESS_FORMS}") from None
    except ValueError as exc:
        raise HardwareError(f"{argument} {address!r}: {exc}") from None
    return value


def check_addresses(stage_address: str, counter_address: str, stage_name: str = "stage address",
                    counter_name: str = "counter address") -> tuple[str, str]:
    """Return the (stage, counter) addresses stripped, checked as one pair (no I/O).

    The one check of a run's addresses, used by the command line (``--stage``/``--counter``),
    the Procedures (and so the windows) and :func:`open_hardware` (scripts): each address is
    "simulated" or one its role's backend opens (:func:`check_address`), both are "simulated"
    or neither is, and two real addresses are not the same device. ``stage_name`` and
    ``counter_name`` are what the messages call them. Raises HardwareError naming them.
    """
    stage = check_address(stage_name, stage_address, "stage")
    counter = check_address(counter_name, counter_address, "counter")
    if (stage == SIMULATED) != (counter == SIMULATED):
        raise HardwareError(f"{stage_name} and {counter_name} must both be 'simulated' or both "
                            f"real addresses (got {stage_address!r} and {counter_address!r})")
    if stage != SIMULATED and stage.lower() == counter.lower():
        raise HardwareError(f"{stage_name} and {counter_name} are the same address {stage!r}: "
                            "the counter has its own port or device (e.g. the next TCP port)")
    return stage, counter


@dataclass
class Hardware:
    """An opened stage and counter (and the simulated microscope behind them, if any)."""

    stage: Stage
    counter: Counter
    microscope: Any = None  # SimulatedMicroscope | None
    clock: Any = None  # object with now()/sleep(); None for wall-clock time
    _closed: bool = field(default=False, repr=False)

    def close(self) -> None:
        """Close the counter and the stage (each attempted even if the other fails)."""
        if self._closed:
            return
        self._closed = True
        for part in (self.counter, self.stage):
            try:
                part.close()
            except Exception:  # noqa: BLE001 - closing must not mask the run's own error
                log.exception("error while closing %r", part)


def open_hardware(stage_address: str = SIMULATED, counter_address: str = SIMULATED,
                  scenario: Any = "default", seed: int = 0, realtime: bool = False,
                  timeout_s: float = DEFAULT_TIMEOUT_S, recovery: bool = True,
                  wrap_link: LinkWrapper | None = None, microscope: Any = None,
                  **sim_overrides: Any) -> Hardware:
    """Open the stage and counter; "simulated" builds the simulated microscope for both.

    Either both addresses are "simulated" or neither is, and two real ones differ
    (:func:`check_addresses`). ``scenario`` (a name or a Scenario),
    ``seed``, ``realtime`` and ``sim_overrides`` (``stage_*``/``counter_*``, see
    SimulatedMicroscope) apply to the simulator only; ``microscope`` re-uses an existing one.
    ``wrap_link`` wraps each byte link before the drivers see it (fault injection). The
    stage's servo state is NOT changed here (SafeStage refuses moves with the servo off).
    ``timeout_s`` bounds every read (s); ``recovery`` False returns the bare drivers.
    Raises HardwareError for bad addresses and :class:`OpenError` (naming the stage or the
    counter, the cause and what to try) when a device cannot be opened.
    """
    if not (isinstance(timeout_s, (int, float)) and 0 < timeout_s <= 60):
        raise HardwareError(f"timeout_s must be in (0, 60] s, got {timeout_s!r}")
    stage_address, counter_address = check_addresses(stage_address, counter_address)
    if stage_address == SIMULATED:
        from .sim.microscope import SimulatedMicroscope

        if microscope is None:
            microscope = SimulatedMicroscope(scenario, seed=int(seed), realtime=realtime,
                                             **sim_overrides)
        stage, counter = microscope.open_drivers(timeout_s, wrap_link)
        hw = Hardware(stage=stage, counter=counter, microscope=microscope,
                      clock=microscope.clock)
    else:
        stage = _open_one("stage", stage_address, timeout_s=timeout_s, wrap_link=wrap_link)
        try:
            counter = _open_one("counter", counter_address, timeout_s=timeout_s,
                                wrap_link=wrap_link)
        except BaseException:
            stage.close()
            raise
        hw = Hardware(stage=stage, counter=counter)
    if recovery:
        hw.stage = RecoveringStage(hw.stage)
        hw.counter = RecoveringCounter(hw.counter)
    return hw
