"""Motion and detector safety: refusals are explicit, nothing outside the box reaches the
controller (checked on the E-727 emulator's own command log), step cap, retreat, overload."""

from __future__ import annotations

import time

import numpy as np
import pytest

from find_plugin.core import Calibration
from find_plugin.hardware import HardwareError, open_hardware
from find_plugin.loops import focus
from find_plugin.loops.options import FocusOptions
from find_plugin.loops.safety import (
    DetectorOverload,
    MotionRefused,
    SafeCounter,
    SafeStage,
    ServoOff,
)


class FakeStage:
    """In-memory Stage: instant moves, every commanded target logged."""

    def __init__(self, start=(50.0, 50.0, 50.0)) -> None:
        self._t = np.array(start, dtype=float)
        self.moves_log: list[np.ndarray] = []
        self.servo = True
        self.halts = 0

    def position_um(self):
        return self._t.copy()

    def target_um(self):
        return self._t.copy()

    def limits_um(self):
        return np.zeros(3), np.full(3, 100.0)

    def move_to_um(self, p):
        self.moves_log.append(np.asarray(p, dtype=float).copy())
        self._t = np.asarray(p, dtype=float).copy()

    def wait_on_target(self, timeout_s, should_stop=None):
        return True

    def servo_on(self):
        return self.servo

    def halt(self):
        self.halts += 1

    def close(self):
        pass


class FakeCounter:
    """Gaussian-PSF Poisson counter on a FakeStage, driven by a numpy Generator."""

    def __init__(self, stage, emitter=(50.0, 50.0, 50.0), peak_cps=200e3, bg_cps=1100.0,
                 sigma=(0.12, 0.10, 0.37), seed=0) -> None:
        self.stage, self.emitter = stage, np.array(emitter, dtype=float)
        self.peak, self.bg, self.sigma = peak_cps, bg_cps, np.array(sigma)
        self.rng = np.random.default_rng(seed)

    def counts(self, dwell_s):
        u = (self.stage.position_um() - self.emitter) / self.sigma
        return int(self.rng.poisson((self.peak * np.exp(-0.5 * u @ u) + self.bg) * dwell_s))

    def rate_cps(self, dwell_s):
        return self.counts(dwell_s) / dwell_s

    def trace_cps(self, n, dwell_s):
        return np.array([self.rate_cps(dwell_s) for _ in range(n)])

    def achieved_dwell_s(self, dwell_s):
        return dwell_s

    def close(self):
        pass


def test_refusal_names_axis_value_and_range_and_is_logged(caplog):
    stage = FakeStage()
    safe = SafeStage.around(stage, (50, 50, 50), 2.0, max_step_um=10.0)
    with pytest.raises(MotionRefused) as info:
        safe.move_to_um((50.0, 52.5, 50.0))
    exc = info.value
    assert isinstance(exc, ValueError)
    assert (exc.axis, exc.value_um, exc.allowed_um) == ("y", 52.5, (48.0, 52.0))
    assert "axis y" in str(exc) and "52.5" in str(exc) and "[48, 52]" in str(exc)
    assert "bounding box" in caplog.text
    assert stage.moves_log == [] and list(safe.refusals) == [exc]


def test_travel_limit_refused_even_with_a_wide_box():
    safe = SafeStage(FakeStage((1.0, 50, 50)), np.full(3, -50.0), np.full(3, 150.0), 5.0)
    with pytest.raises(MotionRefused, match="outside travel") as info:
        safe.move_to_um((-0.5, 50, 50))
    assert info.value.axis == "x" and info.value.allowed_um == (0.0, 100.0)


def test_step_cap_refuses_long_moves_and_travel_splits_them():
    stage = FakeStage()
    safe = SafeStage.around(stage, (50, 50, 50), 5.0, max_step_um=0.5)
    with pytest.raises(MotionRefused, match="step longer") as info:
        safe.move_to_um((50.6, 50, 50))
    assert info.value.value_um == pytest.approx(0.6) and info.value.allowed_um == (0.0, 0.5)
    assert stage.moves_log == []
    assert safe.travel_to_um((52.0, 50.0, 50.0))
    steps = np.diff(np.vstack([[50, 50, 50], *stage.moves_log]), axis=0)
    assert len(stage.moves_log) == 4 and np.all(np.linalg.norm(steps, axis=1) <= 0.5 + 1e-9)


def test_non_finite_and_servo_off_refused():
    stage = FakeStage()
    safe = SafeStage(stage, max_step_um=1.0)
    with pytest.raises(MotionRefused):
        safe.move_to_um((np.nan, 50, 50))
    stage.servo = False
    with pytest.raises(ServoOff, match="servo"):
        safe.move_to_um((50.1, 50, 50))
    assert stage.moves_log == []


def test_retreat_halts_and_returns_to_the_safe_position():
    stage = FakeStage()
    safe = SafeStage.around(stage, (50, 50, 50), 2.0, max_step_um=0.3)
    safe.travel_to_um((51.0, 50.5, 50.0))
    safe.mark_safe((50.5, 50.5, 50.0))
    assert safe.retreat()
    assert stage.halts == 1
    np.testing.assert_allclose(stage.target_um(), (50.5, 50.5, 50.0))
    with pytest.raises(MotionRefused):
        safe.mark_safe((60.0, 50, 50))  # a safe position must itself be allowed


def test_detector_overload_raises_after_the_callback():
    calls = []
    counter = SafeCounter(FakeCounter(FakeStage(), peak_cps=6e6), max_rate_cps=5e6,
                          on_overload=lambda: calls.append("back"))
    with pytest.raises(DetectorOverload, match="above the safe maximum") as info:
        counter.rate_cps(1e-3)
    assert info.value.rate_cps > 5e6 and calls == ["back"]
    with pytest.raises(DetectorOverload):
        counter.trace_cps(3, 1e-3)


def test_counter_overflow_is_a_detector_overload():
    from find_plugin.instruments.sr400 import CounterOverflowError

    class Overflowing(FakeCounter):
        def rate_cps(self, dwell_s):
            raise CounterOverflowError("CA", "counter A overflow")

    counter = SafeCounter(Overflowing(FakeStage()))
    with pytest.raises(DetectorOverload, match="overflow"):
        counter.rate_cps(1e-3)


def test_focus_on_a_too_bright_emitter_stops_and_moves_back():
    stage = FakeStage((50.05, 50.0, 50.1))
    counter = FakeCounter(stage, peak_cps=8e6)
    cal = Calibration(peak_rate_cps=8e6, background_cps=1100, dwell_s=1e-3)
    out = focus(stage, counter, cal, options=FocusOptions(max_rate_cps=5e6))
    assert out.status == "not focused" and "detector overload" in out.reason
    np.testing.assert_allclose(out.final_um, (50.05, 50.0, 50.1))  # back at the start


def test_no_move_outside_the_box_reaches_the_emulator():
    """Focus with a deliberately tiny box on the real driver chain: the run is refused, and
    the E-727 emulator's own command log never holds a target outside the box."""
    hw = open_hardware(seed=3)
    try:
        start = hw.stage.target_um()
        cal = Calibration(peak_rate_cps=200e3, background_cps=1100, dwell_s=2e-3)
        out = focus(hw.stage, hw.counter, cal, options=FocusOptions(
            bounding_box_um=0.05, clock=hw.clock))
        # refused (FiND-6), or, for a method that measures a sample outside the box at the
        # box's edge, ended with the emitter's peak out of reach
        assert (out.status == "not focused" and "motion refused" in out.reason) or (
            out.status == "not found" and ("no emitter there" in out.reason
                                           or "beyond the box" in out.reason)), out.reason
        logged = hw.microscope.stage_emulator.moves_log
        axes = hw.microscope.axis_map
        for _, targets in logged:
            for k, name in enumerate("xyz"):
                if axes[name] in targets:
                    assert abs(targets[axes[name]] - start[k]) <= 0.05 + 1e-9
        np.testing.assert_allclose(hw.stage.target_um(), start, atol=1e-9)
    finally:
        hw.close()


def test_bad_addresses_give_one_clear_error_before_anything_opens():
    with pytest.raises(HardwareError, match="stage address 'banana'"):
        open_hardware("banana", "simulated")
    with pytest.raises(HardwareError, match="both be 'simulated'"):
        open_hardware("simulated", "socket://127.0.0.1:1")


# -- communication faults: one recovery attempt, then a clear error ---------------------------
def test_dropped_stage_reply_flush_err_and_position_reread_then_the_call_is_repeated():
    """Byte-exact on the E-727 emulator: the lost POS? reply is followed by the driver's ERR?,
    then the recovery's ERR? and POS?, then the repeated POS?."""
    from find_plugin.sim.microscope import fault_next_reply

    hw = open_hardware(seed=1)
    try:
        emulator = hw.microscope.stage_emulator
        hw.stage.position_um()
        n = len(emulator.log)
        fault_next_reply(emulator, "drop_reply", 1.0)
        p = hw.stage.position_um()
        assert emulator.log[n:] == [b"POS? 1 2 3\n", b"ERR?\n", b"ERR?\n", b"POS? 1 2 3\n",
                                    b"POS? 1 2 3\n"]
        assert np.all(np.abs(p - hw.microscope.scenario.start_um) < 0.05)
        assert hw.stage.recovered == 1 and "ERR? 0" in hw.stage.events[0]
    finally:
        hw.close()


def test_dropped_counter_reply_flush_ss_then_the_count_is_repeated():
    from find_plugin.sim.microscope import fault_next_reply

    hw = open_hardware(seed=1)
    try:
        emulator = hw.microscope.counter_emulator
        hw.counter.rate_cps(2e-3)
        n = len(emulator.log)
        fault_next_reply(emulator, "drop_reply", 1.0)
        assert hw.counter.rate_cps(2e-3) > 0
        # CR CS SS(lost) SS(driver's diagnosis) | recovery: SS | repeated: CR CS SS QA
        assert emulator.log[n:] == [b"CR", b"CS", b"SS", b"SS", b"SS", b"CR", b"CS", b"SS",
                                    b"QA"]
        assert hw.counter.recovered == 1
    finally:
        hw.close()


def test_a_dead_link_gives_one_clear_error_within_a_second_and_no_second_recovery():
    from find_plugin.loops.recovery import StageFault

    hw = open_hardware(seed=1)
    try:
        emulator = hw.microscope.stage_emulator
        emulator.faults.drop_reply = 1.0
        t0 = time.monotonic()
        with pytest.raises(StageFault) as info:
            hw.stage.position_um()
        assert time.monotonic() - t0 < 1.0
        msg = str(info.value)
        assert "position read (POS?)" in msg and "one recovery attempt" in msg
        assert "no reply" in msg and hw.stage.broken is info.value
        n = len(emulator.log)
        t0 = time.monotonic()
        with pytest.raises(StageFault, match="not tried again"):
            hw.stage.servo_on()
        assert time.monotonic() - t0 < 0.6 and b"POS? 1 2 3\n" not in emulator.log[n:]
        emulator.faults.drop_reply = 0.0  # the link is back: calls work and recover again
        assert hw.stage.servo_on() and hw.stage.broken is None
    finally:
        hw.close()


def test_refusals_and_overflow_are_not_communication_faults():
    from find_plugin.instruments.sr400 import CounterOverflowError
    from find_plugin.loops.recovery import RecoveringCounter, RecoveringStage

    class Refusing(FakeStage):
        def move_to_um(self, p):
            raise ValueError("target outside the travel range")

    stage = RecoveringStage(Refusing())
    with pytest.raises(ValueError, match="travel range"):
        stage.move_to_um((50, 50, 50))
    assert stage.recoveries == 0

    class Overflowing(FakeCounter):
        def rate_cps(self, dwell_s):
            raise CounterOverflowError("overflow")

    counter = SafeCounter(RecoveringCounter(Overflowing(FakeStage())))
    with pytest.raises(DetectorOverload, match="overflow"):
        counter.rate_cps(1e-3)
    assert counter.counter.recoveries == 0


def test_a_fault_that_persists_after_the_recovery_names_both_errors():
    from find_plugin.instruments.pi_gcs import GCSTimeoutError
    from find_plugin.loops.recovery import RecoveringStage, StageFault

    class Flaky(FakeStage):
        fails = 2

        def position_um(self):
            if self.fails:
                self.fails -= 1
                raise GCSTimeoutError("POS? 1 2 3", "no reply within the timeout")
            return super().position_um()

        def target_um(self):
            return self._t.copy()

    once = Flaky()
    once.fails = 1
    assert np.allclose(RecoveringStage(once).target_um(), 50.0)  # untouched call
    twice = RecoveringStage(Flaky())
    with pytest.raises(StageFault) as info:
        twice.position_um()  # first try fails, the recovery's POS? fails: gave up
    assert info.value.first_error.code == -1 and "recovery: failed" in str(info.value)
    ok = Flaky()
    ok.fails = 1
    wrapped = RecoveringStage(ok)
    wrapped.target_um()
    assert np.allclose(wrapped.position_um(), 50.0) and wrapped.recovered == 1
