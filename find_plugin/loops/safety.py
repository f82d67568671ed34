"""Motion and detector safety: the one layer every procedure's moves and counts go through.

:class:`SafeStage` wraps any :class:`~find_plugin.instruments.interfaces.Stage` and refuses (never
clamps) a move that leaves the controller's travel, leaves the procedure's bounding box, or is
longer than the step cap; it checks the servo before moving and never sends AutoZero (it has no
way to). :class:`SafeCounter` wraps any Counter and turns a rate above ``max_rate_cps`` or a
counter overflow (:class:`~find_plugin.instruments.errors.DetectorOverflow`) into
:class:`DetectorOverload`, so the procedure can move back and report.
Positions in µm, rates in counts/s, times in s.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable

import numpy as np

from ..instruments.errors import DetectorOverflow
from ..instruments.interfaces import Counter, Stage

log = logging.getLogger(__name__)

AXES = ("x", "y", "z")

#: Slack (µm) allowed on the step cap and box edges for floating-point round-off.
_TOLERANCE_UM = 1e-9


class MotionRefused(ValueError):
    """A move was refused before reaching the controller.

    Attributes: ``axis`` ("x", "y", "z", or "xyz" for the whole move), ``value_um`` (the value
    refused: a coordinate or a step length), ``allowed_um`` ((low, high) range in µm) and
    ``reason``.
    """

    def __init__(self, axis: str, value_um: float, allowed_um: tuple[float, float],
                 reason: str) -> None:
        self.axis = axis
        self.value_um = float(value_um)
        self.allowed_um = (float(allowed_um[0]), float(allowed_um[1]))
        self.reason = reason
        super().__init__(
            f"move refused ({reason}): axis {axis} value {self.value_um:.6g} µm outside the "
            f"allowed range [{self.allowed_um[0]:.6g}, {self.allowed_um[1]:.6g}] µm")


class ServoOff(MotionRefused):
    """A move was refused because closed-loop servo is off on at least one axis."""

    def __init__(self) -> None:
        super().__init__("xyz", 0.0, (1.0, 1.0), "servo off")
        self.args = ("move refused: closed-loop servo is off (switch it on with SVO; "
                     "find-plugin never moves an open-loop stage)",)


class DetectorOverload(RuntimeError):
    """The count rate exceeded the detector's safe maximum (or the counter overflowed)."""

    def __init__(self, rate_cps: float, max_rate_cps: float, detail: str = "") -> None:
        self.rate_cps = float(rate_cps)
        self.max_rate_cps = float(max_rate_cps)
        msg = (f"detector overload: {self.rate_cps:.6g} counts/s above the safe maximum "
               f"{self.max_rate_cps:.6g} counts/s")
        super().__init__(msg + (f" ({detail})" if detail else ""))


def _vec3(name: str, value) -> np.ndarray:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.shape != (3,):
        raise ValueError(f"{name} must have 3 values (x, y, z) in µm, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return arr


class SafeStage:
    """A Stage whose every move is checked against travel, a bounding box and a step cap.

    Args:
        stage: the wrapped stage (may itself be a SafeStage: both sets of checks apply).
        box_lower_um, box_upper_um: (3,) bounding box in µm; None for the travel limits.
        max_step_um: the longest single commanded move (Euclidean, µm) from the last target.
        safe_position_um: where :meth:`retreat` goes; default the target at wrap time.
        check_servo: query the servo state before every move.
    """

    def __init__(self, stage: Stage, box_lower_um=None, box_upper_um=None,
                 max_step_um: float = 1.0, safe_position_um=None, check_servo: bool = True
                 ) -> None:
        if not (np.isfinite(max_step_um) and max_step_um > 0):
            raise ValueError(f"max_step_um must be > 0 µm, got {max_step_um!r}")
        self.stage = stage
        lower, upper = stage.limits_um()
        self.travel_lower_um = _vec3("travel lower limit", lower)
        self.travel_upper_um = _vec3("travel upper limit", upper)
        lo = self.travel_lower_um if box_lower_um is None else _vec3("box_lower_um", box_lower_um)
        hi = self.travel_upper_um if box_upper_um is None else _vec3("box_upper_um", box_upper_um)
        if np.any(hi < lo):
            raise ValueError(f"bounding box lower {lo} µm must be <= upper {hi} µm")
        self.box_lower_um = lo
        self.box_upper_um = hi
        self.max_step_um = float(max_step_um)
        self.check_servo = check_servo
        # the latest refusals (bounded: a survey runs for hours; each is also logged)
        self.refusals: deque[MotionRefused] = deque(maxlen=100)
        self._target = _vec3("stage target", stage.target_um())
        self.safe_position_um = (self._target.copy() if safe_position_um is None
                                 else _vec3("safe_position_um", safe_position_um))

    @classmethod
    def around(cls, stage: Stage, centre_um, half_size_um, max_step_um: float,
               check_servo: bool = True) -> SafeStage:
        """Return a SafeStage whose box is ``centre_um`` ± ``half_size_um`` (scalar or (3,))."""
        centre = _vec3("centre_um", centre_um)
        half = np.broadcast_to(np.asarray(half_size_um, dtype=float), (3,))
        if not np.all(np.isfinite(half)) or np.any(half <= 0):
            raise ValueError(f"bounding box half-size must be > 0 µm, got {half_size_um!r}")
        return cls(stage, centre - half, centre + half, max_step_um, safe_position_um=centre,
                   check_servo=check_servo)

    # -- limits -----------------------------------------------------------------------------
    def limits_um(self) -> tuple[np.ndarray, np.ndarray]:
        """Get the allowed (lower, upper) µm: the travel intersected with the bounding box."""
        return (np.maximum(self.travel_lower_um, self.box_lower_um),
                np.minimum(self.travel_upper_um, self.box_upper_um))

    def check(self, position_um) -> np.ndarray:
        """Return ``position_um`` as (3,) if a move there is allowed; else raise MotionRefused."""
        try:
            p = _vec3("position_um", position_um)
        except ValueError as exc:
            raise self._refuse(MotionRefused("xyz", float("nan"), (np.nan, np.nan),
                                             str(exc))) from None
        for k, axis in enumerate(AXES):
            lo, hi = self.travel_lower_um[k], self.travel_upper_um[k]
            if not lo - _TOLERANCE_UM <= p[k] <= hi + _TOLERANCE_UM:
                raise self._refuse(MotionRefused(axis, p[k], (lo, hi), "outside travel"))
            lo, hi = self.box_lower_um[k], self.box_upper_um[k]
            if not lo - _TOLERANCE_UM <= p[k] <= hi + _TOLERANCE_UM:
                raise self._refuse(MotionRefused(axis, p[k], (lo, hi), "outside bounding box"))
        step = float(np.linalg.norm(p - self._target))
        if step > self.max_step_um + _TOLERANCE_UM:
            raise self._refuse(MotionRefused("xyz", step, (0.0, self.max_step_um),
                                             "step longer than the cap"))
        return p

    def _refuse(self, exc: MotionRefused) -> MotionRefused:
        self.refusals.append(exc)
        log.warning("%s", exc)
        return exc

    # -- Stage protocol ---------------------------------------------------------------------
    def move_to_um(self, position_um) -> None:
        """Set a checked absolute move (µm); raises MotionRefused instead of moving otherwise."""
        p = self.check(position_um)
        if self.check_servo and not self.stage.servo_on():
            raise self._refuse(ServoOff())
        self.stage.move_to_um(p)
        self._target = p

    def travel_to_um(self, position_um, should_stop: Callable[[], bool] | None = None,
                     settle_timeout_s: float = 1.0) -> bool:
        """Move to ``position_um`` in checked steps no longer than the cap, waiting on target.

        Returns False if stopped or a wait timed out (the stage then holds where it got to).
        """
        goal = _vec3("position_um", position_um)
        self.check_target_only(goal)
        while True:
            delta = goal - self._target
            dist = float(np.linalg.norm(delta))
            if dist <= _TOLERANCE_UM:
                return True
            if should_stop is not None and should_stop():
                return False
            frac = min(1.0, self.max_step_um / dist)
            nxt = goal if frac >= 1.0 else self._target + delta * frac
            self.move_to_um(nxt)
            if not self.wait_on_target(settle_timeout_s, should_stop):
                return False

    def check_target_only(self, position_um) -> None:
        """Raise MotionRefused if ``position_um`` is outside travel or box (step not checked)."""
        saved, self._target = self._target, _vec3("position_um", position_um)
        try:
            self.check(position_um)
        finally:
            self._target = saved

    def position_um(self) -> np.ndarray:
        """Measure the (x, y, z) sensor position in µm."""
        return np.asarray(self.stage.position_um(), dtype=float)

    def target_um(self) -> np.ndarray:
        """Get the last commanded (x, y, z) target in µm."""
        return self._target.copy()

    def wait_on_target(self, timeout_s: float, should_stop: Callable[[], bool] | None = None
                       ) -> bool:
        """Wait until on target (see Stage.wait_on_target)."""
        return self.stage.wait_on_target(timeout_s, should_stop)

    def servo_on(self) -> bool:
        """Get whether closed-loop servo is on for all three axes."""
        return self.stage.servo_on()

    def halt(self) -> None:
        """Stop all motion now and re-read the target from the controller."""
        self.stage.halt()
        try:
            self._target = _vec3("stage target", self.stage.target_um())
        except Exception:  # noqa: BLE001 - keep the last known target if the read fails
            log.exception("could not re-read the stage target after halt")

    def close(self) -> None:
        """Release the wrapped stage."""
        self.stage.close()

    # -- safe position ----------------------------------------------------------------------
    def mark_safe(self, position_um) -> None:
        """Set the position :meth:`retreat` returns to (last good focus), after checking it."""
        p = _vec3("safe_position_um", position_um)
        self.check_target_only(p)
        self.safe_position_um = p

    def retreat(self, settle_timeout_s: float = 1.0) -> bool:
        """Halt, then travel to the safe position in capped steps. Returns True when there.

        Never raises: a refused or failed move is logged and the stage holds where it is.
        """
        if not halt_quietly(self):
            return False
        try:
            return self.travel_to_um(self.safe_position_um, None, settle_timeout_s)
        except MotionRefused:
            log.exception("retreat to %s µm refused; the stage holds where it is",
                          self.safe_position_um)
        except Exception:  # noqa: BLE001 - a failing link: nothing more can be done here
            log.exception("retreat to %s µm failed", self.safe_position_um)
        return False


def halt_quietly(stage: Stage) -> bool:
    """Halt ``stage``; return False (and log why) instead of raising when that fails."""
    try:
        stage.halt()
        return True
    except Exception:  # noqa: BLE001 - used on error paths, which must not raise again
        log.exception("could not halt the stage")
        return False


def travel_quietly(stage: SafeStage, position_um, settle_timeout_s: float = 1.0) -> bool:
    """Travel to ``position_um`` in checked steps; False (logged) instead of raising."""
    try:
        return stage.travel_to_um(position_um, None, settle_timeout_s)
    except Exception:  # noqa: BLE001 - used on error paths, which must not raise again
        log.exception("could not travel to %s µm", np.round(np.asarray(position_um), 4))
        return False


class SafeCounter:
    """A Counter that refuses to keep counting above ``max_rate_cps`` (SPAD protection).

    A rate above the maximum (or a counter's DetectorOverflow) raises :class:`DetectorOverload`
    after calling ``on_overload()`` (e.g. a stage retreat), so counting stops at once.
    """

    def __init__(self, counter: Counter, max_rate_cps: float = 5e6,
                 on_overload: Callable[[], object] | None = None) -> None:
        if not (np.isfinite(max_rate_cps) and max_rate_cps > 0):
            raise ValueError(f"max_rate_cps must be > 0 counts/s, got {max_rate_cps!r}")
        self.counter = counter
        self.max_rate_cps = float(max_rate_cps)
        self.on_overload = on_overload
        self.overloads = 0

    def _overload(self, rate_cps: float, detail: str = "") -> DetectorOverload:
        self.overloads += 1
        exc = DetectorOverload(rate_cps, self.max_rate_cps, detail)
        log.error("%s", exc)
        if self.on_overload is not None:
            self.on_overload()
        return exc

    def _guard(self, call: Callable[[], object]):
        try:
            return call()
        except DetectorOverflow as exc:
            raise self._overload(float("inf"), f"counter overflow: {exc}") from exc

    def rate_cps(self, dwell_s: float) -> float:
        """Measure the count rate in counts/s over one dwell; DetectorOverload above maximum."""
        rate = float(self._guard(lambda: self.counter.rate_cps(dwell_s)))
        if rate > self.max_rate_cps:
            raise self._overload(rate)
        return rate

    def counts(self, dwell_s: float) -> int:
        """Measure the counts in one dwell of ``dwell_s`` s; DetectorOverload above maximum."""
        n = int(self._guard(lambda: self.counter.counts(dwell_s)))
        if n > self.max_rate_cps * self.counter.achieved_dwell_s(dwell_s):
            raise self._overload(n / self.counter.achieved_dwell_s(dwell_s))
        return n

    def trace_cps(self, n_periods: int, dwell_s: float) -> np.ndarray:
        """Measure ``n_periods`` rates in counts/s; DetectorOverload if any is above maximum."""
        trace = np.asarray(self._guard(lambda: self.counter.trace_cps(n_periods, dwell_s)),
                           dtype=float)
        if trace.size and float(trace.max()) > self.max_rate_cps:
            raise self._overload(float(trace.max()))
        return trace

    def achieved_dwell_s(self, dwell_s: float) -> float:
        """Get the dwell (s) the hardware really uses for ``dwell_s``."""
        return self.counter.achieved_dwell_s(dwell_s)

    def close(self) -> None:
        """Release the wrapped counter."""
        self.counter.close()
