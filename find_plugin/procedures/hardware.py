"""Hardware selection in one place: the simulator (default) or a real E-727 + SR400.

``open_hardware("simulated", "simulated", scenario, seed)`` builds a
:class:`~find_plugin.sim.microscope.SimulatedMicroscope` and talks to its emulators through the
real drivers (PIGCSController + GCSStage, SR400 + SR400Counter) over the in-process PyMeasure
adapter, so every byte a real instrument would see is exchanged. Any other address goes through
:func:`~find_plugin.instruments.pi_gcs.open_gcs` and
:func:`~find_plugin.instruments.sr400.open_sr400`.
Addresses are validated before anything is opened, and nothing moves here.

Both instruments are returned wrapped in :class:`~.recovery.RecoveringStage` /
:class:`~.recovery.RecoveringCounter` (one recovery attempt on a communication fault, then a
clear error), and every read is bounded by ``timeout_s`` (default :data:`DEFAULT_TIMEOUT_S`),
so that no call blocks a procedure's ``should_stop()`` polling for more than about a second.
"""

from __future__ import annotations

import logging
import re
import time
from dataclasses import dataclass, field
from typing import Any

from ..instruments.interfaces import Counter, Stage

log = logging.getLogger(__name__)

SIMULATED = "simulated"

#: Read timeout of every instrument exchange (s). The E-727 answers in a few ms (TCP or
#: 115200 baud) and the SR400 in ~10 ms at 9600 baud; a lost reply costs two timeouts in the
#: drivers (the query and its error check), a recovery one more, a repeated call two: < 1 s.
DEFAULT_TIMEOUT_S = 0.2

#: Extra time (s) the SR400 driver allows on top of a dwell before "no data ready".
COUNTER_MARGIN_S = 0.5

_ADDRESS_PATTERNS = (
    re.compile(r"^[a-z][a-z0-9+.-]*://\S+$", re.IGNORECASE),  # pyserial URL, socket://host:port
    re.compile(r"^/dev/\S+$"),  # serial device
    re.compile(r"^COM\d+$", re.IGNORECASE),
    re.compile(r"^\S+::\S+$"),  # VISA resource
)


class HardwareError(ValueError):
    """A hardware address is malformed or the hardware could not be opened (names which)."""


def check_address(argument: str, address: str) -> str:
    """Return ``address`` stripped if it is "simulated" or a recognised address form.

    Raises HardwareError naming ``argument`` and the accepted forms otherwise.
    """
    if not isinstance(address, str) or not address.strip():
        raise HardwareError(f"{argument} must be 'simulated' or an address, got {address!r}")
    value = address.strip()
    if value.lower() == SIMULATED:
        return SIMULATED
    if any(p.match(value) for p in _ADDRESS_PATTERNS):
        return value
    raise HardwareError(
        f"{argument} {address!r} is not 'simulated', a pyserial URL ('socket://host:port'), a "
        f"serial port ('/dev/ttyUSB0', 'COM3') or a VISA resource "
        f"('TCPIP::192.168.0.5::50000::SOCKET')")


@dataclass
class Hardware:
    """An opened stage and counter (and the simulated microscope behind them, if any)."""

    stage: Stage
    counter: Counter
    microscope: Any = None  # SimulatedMicroscope | None
    clock: Any = None  # object with now()/sleep(); None for wall-clock time
    _closed: bool = field(default=False, repr=False)

    def now(self) -> float:
        """Return the current time in s (the simulator's clock, else time.monotonic())."""
        return self.clock.now() if self.clock is not None else time.monotonic()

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
                  scenario: str = "default", seed: int = 0, realtime: bool = False,
                  timeout_s: float = DEFAULT_TIMEOUT_S, recovery: bool = True,
                  **sim_overrides: Any) -> Hardware:
    """Open the stage and counter; "simulated" builds the simulated microscope for both.

    Either both addresses are "simulated" or neither is. ``scenario``/``seed``/``realtime``
    and ``sim_overrides`` (``stage_*``/``counter_*``, see SimulatedMicroscope) apply to the
    simulator only. The stage's servo state is NOT changed here (SafeStage refuses moves with
    the servo off). ``timeout_s`` bounds every read (s); ``recovery`` False returns the bare
    drivers' Stage/Counter (tests of the drivers themselves).
    """
    if not (isinstance(timeout_s, (int, float)) and 0 < timeout_s <= 60):
        raise HardwareError(f"timeout_s must be in (0, 60] s, got {timeout_s!r}")
    stage_address = check_address("stage address", stage_address)
    counter_address = check_address("counter address", counter_address)
    if (stage_address == SIMULATED) != (counter_address == SIMULATED):
        raise HardwareError(
            "stage and counter must both be 'simulated' or both real addresses "
            f"(got stage {stage_address!r}, counter {counter_address!r})")
    if stage_address == SIMULATED:
        hw = _open_simulated(scenario, int(seed), realtime, timeout_s, **sim_overrides)
    else:
        hw = _open_real(stage_address, counter_address, timeout_s)
    if recovery:
        from .recovery import RecoveringCounter, RecoveringStage

        hw.stage = RecoveringStage(hw.stage)
        hw.counter = RecoveringCounter(hw.counter)
    return hw


def _open_simulated(scenario: str, seed: int, realtime: bool, timeout_s: float,
                    **overrides: Any) -> Hardware:
    from ..instruments.counter import SR400Counter
    from ..instruments.pi_gcs import PIGCSController
    from ..instruments.sr400 import SR400
    from ..instruments.stage import GCSStage
    from ..sim.microscope import DEFAULT_AXIS_MAP, SimulatedMicroscope

    microscope = SimulatedMicroscope(scenario, seed=seed, realtime=realtime, **overrides)
    clock = microscope.clock
    controller = PIGCSController(microscope.stage_adapter(timeout_s), name="E-727 (simulated)")
    stage = GCSStage(controller, axis_map=microscope.axis_map or DEFAULT_AXIS_MAP,
                     sleep=clock.sleep, monotonic=clock.now)
    sr400 = SR400(microscope.counter_adapter(timeout_s), name="SR400 (simulated)",
                  sleep=clock.sleep, monotonic=clock.now, timeout_margin_s=COUNTER_MARGIN_S)
    counter = SR400Counter(sr400, connect=True, dwell_s=microscope.scenario.dwell_s)
    return Hardware(stage=stage, counter=counter, microscope=microscope, clock=clock)


def _open_real(stage_address: str, counter_address: str, timeout_s: float) -> Hardware:
    from ..instruments.counter import SR400Counter
    from ..instruments.pi_gcs import open_gcs
    from ..instruments.sr400 import open_sr400
    from ..instruments.stage import GCSStage

    try:
        controller = open_gcs(stage_address, timeout_s=timeout_s)
    except Exception as exc:
        raise HardwareError(f"cannot open the stage at {stage_address!r}: {exc}") from exc
    try:
        sr400 = open_sr400(counter_address, timeout_s=timeout_s,
                           timeout_margin_s=COUNTER_MARGIN_S)
        counter = SR400Counter(sr400, connect=True)
    except Exception as exc:
        try:
            controller.adapter.close()
        finally:
            raise HardwareError(
                f"cannot open the counter at {counter_address!r}: {exc}") from exc
    return Hardware(stage=GCSStage(controller), counter=counter)
