"""The :class:`~find_plugin.instruments.interfaces.Stage` protocol on a PI GCS controller.

Which controller axis is x, y or z is configuration (``axis_map``). Positions are in µm in
(x, y, z) order, times in s. This layer refuses targets outside the controller's travel limits
(``TMN?``/``TMX?``, via :meth:`PIGCSController.move_all`) but applies no other safety policy.

:func:`open_gcs_stage` opens one from an address and checks that a GCS controller answers
(the backend registry's stage opener): a device that closes the link at once is reported busy,
the error an earlier session left latched is read and cleared (``ERR?``, logged), and a
controller without the three axes is refused naming the axes found and needed.
:meth:`GCSStage.recover` is the GCS recovery a generic recovery layer calls after a
communication fault.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping

import numpy as np
from pymeasure.adapters import Adapter

from . import transport
from .errors import OpenFailed
from .pi_gcs import GCSError, PIGCSController, open_gcs
from .transport import Link, LinkWrapper

log = logging.getLogger(__name__)

AXIS_NAMES = ("x", "y", "z")
#: How long :meth:`GCSStage.recover` waits for a late reply after a set command's error check
#: timed out (s): with the drivers' 0.2 s timeouts the whole recovery stays under ~1 s.
LATE_REPLY_S = 0.35


class GCSStage:
    """An XYZ stage on a :class:`PIGCSController`.

    :param controller: the GCS controller (connected lazily on first use).
    :param axis_map: controller axis id for each of ``"x"``, ``"y"``, ``"z"``.
    :param sleep: sleep function used while waiting (s); a simulator passes ``clock.sleep``.
    :param monotonic: time source for timeouts (s); a simulator passes ``clock.now``.
    :param poll_s: ``ONT?`` polling interval in s while waiting on target.
    """

    def __init__(
        self,
        controller: PIGCSController,
        axis_map: Mapping[str, str] | None = None,
        sleep: Callable[[float], None] = time.sleep,
        monotonic: Callable[[], float] = time.monotonic,
        poll_s: float = 1e-3,
    ) -> None:
        mapping = dict(axis_map) if axis_map is not None else {"x": "1", "y": "2", "z": "3"}
        if sorted(mapping) != sorted(AXIS_NAMES):
            raise ValueError(f"axis_map must map exactly 'x', 'y', 'z', got {mapping!r}")
        ids = tuple(str(mapping[name]) for name in AXIS_NAMES)
        if len(set(ids)) != 3:
            raise ValueError(f"axis_map must use three distinct controller axes, got {mapping!r}")
        if not poll_s > 0:
            raise ValueError(f"poll_s must be > 0 s, got {poll_s!r}")
        self.controller = controller
        self.axis_map = {name: mapping[name] for name in AXIS_NAMES}
        self.axis_ids = ids  # controller axis ids in (x, y, z) order
        self._sleep = sleep
        self._monotonic = monotonic
        self.poll_s = float(poll_s)
        self._checked = False
        #: transport-level recovery (flush, re-open a lost TCP link) used by :meth:`recover`
        self.link = Link(controller.adapter, flush_hook=controller.flush_input)

    def _axes(self) -> tuple[str, ...]:
        if not self._checked:
            known = self.controller.connect()
            missing = [a for a in self.axis_ids if a not in known]
            if missing:
                raise ValueError(f"axis_map names axes {missing} that the controller does not "
                                 f"have (SAI?: {known})")
            self._checked = True
        return self.axis_ids

    def _xyz(self, values: Mapping[str, float]) -> np.ndarray:
        return np.array([values[a] for a in self._axes()], dtype=float)

    def position_um(self) -> np.ndarray:
        """Measure the (x, y, z) sensor position in µm (one ``POS?`` query)."""
        return self._xyz(self.controller.positions(self._axes()))

    def target_um(self) -> np.ndarray:
        """Get the last commanded (x, y, z) target in µm (one ``MOV?`` query)."""
        return self._xyz(self.controller.targets(self._axes()))

    def limits_um(self) -> tuple[np.ndarray, np.ndarray]:
        """Get the (lower, upper) travel limits in µm, each as (x, y, z) (cached TMN?/TMX?)."""
        limits = self.controller.travel_limits(self._axes())
        lower = np.array([limits[a][0] for a in self.axis_ids])
        upper = np.array([limits[a][1] for a in self.axis_ids])
        return lower, upper

    def move_to_um(self, position_um: np.ndarray) -> None:
        """Set a simultaneous absolute move of x, y, z (µm) in one ``MOV`` line.

        Raises ValueError (nothing sent) for a target outside the travel limits and
        :class:`~find_plugin.instruments.pi_gcs.GCSError` when the controller refuses the move.
        """
        target = np.asarray(position_um, dtype=float)
        if target.shape != (3,) or not np.all(np.isfinite(target)):
            raise ValueError(f"position_um must be 3 finite values (x, y, z) in µm, "
                             f"got {position_um!r}")
        axes = self._axes()
        self.controller.move_all({a: float(v) for a, v in zip(axes, target, strict=True)})

    def wait_on_target(self, timeout_s: float, should_stop: Callable[[], bool] | None = None
                       ) -> bool:
        """Wait until x, y and z are on target (True); False on timeout (``timeout_s`` s) or
        when ``should_stop()`` becomes true (checked at least every poll, never > 1 s apart)."""
        return self.controller.wait_until_on_target(
            timeout_s, should_stop=should_stop, poll_s=self.poll_s, sleep=self._sleep,
            monotonic=self._monotonic, axes=self._axes())

    def servo_on(self) -> bool:
        """Get whether the closed-loop servo is on for x, y and z (one ``SVO?`` query)."""
        return all(self.controller.servo_states(self._axes()).values())

    def enable_servo(self) -> None:
        """Switch the closed-loop servo of x, y and z on (one ``SVO`` line)."""
        self.controller.set_servo(True, self._axes())

    def halt(self) -> None:
        """Stop all motion now (``HLT`` on x, y, z); the stage holds where it is. The error 10
        that HLT latches is read and cleared (other codes raise GCSError)."""
        self.controller.halt(self._axes())

    def close(self) -> None:
        """Release the connection (the stage keeps its position)."""
        self.controller.shutdown()
        self.controller.adapter.close()

    def recover(self, error: BaseException) -> str:
        """Recover from a communication fault ``error``: re-open a lost TCP link, flush the
        input (and late bytes), read and clear the latched error (``ERR?``) and re-read the
        position (``POS?``). Returns what was done and seen; raises if that fails too."""
        # a set command's error check that timed out came after one timeout only: its reply
        # may still be on its way, so wait for it before talking again (a query already
        # waited for its reply and for ERR?)
        late = isinstance(error, GCSError) and error.code == -1 and not error.command.endswith("?")
        with self.controller.lock:
            seen = self.link.restore(error, LATE_REPLY_S if late else None)
            seen.append(f"ERR? {int(self.controller.error)}")
            p = self.position_um()
        return ", ".join(seen + ["POS? (" + ", ".join(f"{v:.4f}" for v in p) + ") µm"])


def identify(controller: PIGCSController, address: str) -> str:
    """Return the controller's ``*IDN?``; OpenFailed when nothing GCS-like answers, or when
    the device closed the link at once (busy: another client holds it)."""
    try:
        idn = str(controller.id)
    except GCSError as exc:
        if transport.peer_closed(controller.adapter):
            raise OpenFailed(address, transport.busy_cause(address),
                             transport.BUSY_HINT) from exc
        raise OpenFailed(address, f"no reply to *IDN? from {address}: not a PI GCS controller",
                         "is this the stage's address (and not the counter's)?") from exc
    if "PI" not in idn and "Physik" not in idn:
        raise OpenFailed(address, f"{address} answered *IDN? with {idn[:60]!r}: not a PI "
                         "GCS controller", "is this the stage's address?")
    return idn


def open_gcs_stage(address: str, *, timeout_s: float = 0.2, wrap_link: LinkWrapper | None = None,
                   axis_map: Mapping[str, str] | None = None, **kwargs) -> GCSStage:
    """Open a GCSStage at ``address`` (see :func:`~.pi_gcs.open_gcs`) and check that a PI GCS
    controller answers; raises :class:`~.errors.OpenFailed` naming the cause."""
    controller = open_gcs(address, timeout_s=timeout_s, wrap_link=wrap_link, **kwargs)
    try:
        identify(controller, address)
        clear_latched_error(controller, address)
        stage = GCSStage(controller, axis_map=axis_map)
        check_axes(stage, address)
    except BaseException:
        controller.adapter.close()
        raise
    return stage


def clear_latched_error(controller: PIGCSController, address: str) -> int:
    """Read and clear the error an earlier session left latched (``ERR?``), so that it is not
    blamed on this run's first command; log it when there was one. Returns the code."""
    code = int(controller.error)
    if code:
        log.warning("stage %s: cleared the error %d an earlier session left latched (ERR?)",
                    address, code)
    return code


def check_axes(stage: GCSStage, address: str) -> None:
    """Check that the controller has the three axes the run needs (``SAI?``); OpenFailed
    naming the axes found and the axes needed otherwise."""
    known = tuple(stage.controller.connect())
    missing = [a for a in stage.axis_ids if a not in known]
    if missing:
        found = ", ".join(known) or "none"
        needed = ", ".join(f"{n} on axis {a}" for n, a in stage.axis_map.items())
        raise OpenFailed(address, f"the controller at {address} has {len(known)} "
                         f"ax{'i' if len(known) == 1 else 'e'}s ({found}) but the run needs 3 "
                         f"({needed})", "give the address of the XYZ controller")


def gcs_stage_on(adapter: Adapter, *, name: str = "PI GCS 2.0 controller",
                 axis_map: Mapping[str, str] | None = None,
                 sleep: Callable[[float], None] = time.sleep,
                 monotonic: Callable[[], float] = time.monotonic) -> GCSStage:
    """Return a GCSStage on an already open PyMeasure ``adapter`` (e.g. an emulator's)."""
    return GCSStage(PIGCSController(adapter, name=name), axis_map=axis_map, sleep=sleep,
                    monotonic=monotonic)
