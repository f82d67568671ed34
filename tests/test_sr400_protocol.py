"""Byte-exact protocol tests of the SR400 driver (pymeasure.test.expected_protocol)."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest
from pymeasure.test import expected_protocol

from find_plugin.instruments.sr400 import (
    SR400,
    CounterCommandError,
    CounterError,
    CounterOverflowError,
    CounterTimeoutError,
    Status,
    achieved_dwell,
    format_one_digit,
    is_one_digit,
    nearest_one_digit,
    open_sr400,
    preset_for_dwell,
)

OK = ("SS", "0")


class FakeTime:
    """Injectable monotonic/sleep pair: sleeping advances the fake time."""

    def __init__(self) -> None:
        self.t = 100.0
        self.sleeps: list[float] = []

    def monotonic(self) -> float:
        return self.t

    def sleep(self, dt: float) -> None:
        self.sleeps.append(dt)
        self.t += dt


def sr400(pairs, **kwargs):
    return expected_protocol(SR400, pairs, **kwargs)


# -- conformance --------------------------------------------------------------------------------
def test_init_conventions_and_no_communication():
    with sr400([], name="my counter") as inst:
        assert inst.name == "my counter"
        assert inst.SCPI is False
    with sr400([]) as inst:
        assert inst.name == "SRS SR400 photon counter"


def test_property_docstrings_start_with_control_measure_get_set():
    from find_plugin.instruments import sr400 as module

    classes = [SR400, module.CounterA, module.CounterB, module.CounterT]
    checked = 0
    for cls in classes:
        for name, attr in inspect.getmembers(cls):
            if name.startswith("_") or not isinstance(attr, property):
                continue
            if cls is SR400 and name in {"complete", "id", "next_error", "options"}:
                continue  # pymeasure's own SCPI placeholders
            doc = (attr.__doc__ or "").strip()
            assert doc.split()[0] in {"Control", "Measure", "Get", "Set"}, (cls, name, doc)
            checked += 1
    assert checked >= 20


# -- the preset rule (pure) --------------------------------------------------------------------
@pytest.mark.parametrize("dwell_s, preset, achieved", [
    (0.012, 100_000, 0.01),
    (0.0015, 20_000, 0.002),      # a tie rounds up
    (0.00149, 10_000, 0.001),
    (0.01, 100_000, 0.01),
    (0.095, 1_000_000, 0.1),      # 9.5 rounds up into the next decade
    (0.0849, 800_000, 0.08),
    (1.0, 10_000_000, 1.0),
    (1e-7, 1, 1e-7),
    (9e4, 900_000_000_000, 9e4),
    (0.3, 3_000_000, 0.3),
])
def test_preset_for_dwell_nearest_one_digit(dwell_s, preset, achieved):
    assert preset_for_dwell(dwell_s) == preset
    assert achieved_dwell(dwell_s) == pytest.approx(achieved, rel=1e-12)
    assert is_one_digit(preset)


@pytest.mark.parametrize("dwell_s", [0.0, -1.0, 4e-8, 9.6e4, float("nan"), float("inf"), "x"])
def test_preset_for_dwell_rejects(dwell_s):
    with pytest.raises(ValueError, match="dwell_s"):
        preset_for_dwell(dwell_s)


def test_one_digit_helpers():
    assert format_one_digit(100000) == "1E5"
    assert format_one_digit(2e-3) == "2E-3"
    assert format_one_digit(9e11) == "9E11"
    with pytest.raises(ValueError):
        format_one_digit(12)
    assert float(nearest_one_digit(149)) == 100
    assert float(nearest_one_digit(150)) == 200
    assert not is_one_digit(12) and not is_one_digit(-1) and is_one_digit(0.3)


# -- instrument-level properties ----------------------------------------------------------------
@pytest.mark.parametrize("mode, code", [("A,B", 0), ("A-B", 1), ("A+B", 2),
                                        ("A for B preset", 3)])
def test_counting_mode(mode, code):
    with sr400([(f"CM{code}", None), OK, ("CM", str(code))]) as inst:
        inst.counting_mode = mode
        assert inst.counting_mode == mode


def test_counting_mode_invalid():
    with sr400([]) as inst, pytest.raises(ValueError):
        inst.counting_mode = "A*B"


def test_number_of_periods():
    with sr400([("NP2000", None), OK, ("NP", "17")]) as inst:
        inst.number_of_periods = 2000
        assert inst.number_of_periods == 17
    with sr400([]) as inst:
        for bad in (0, 2001, 1.5):
            with pytest.raises(ValueError):
                inst.number_of_periods = bad


@pytest.mark.parametrize("value, code", [("stop", 0), ("restart", 1)])
def test_end_of_scan(value, code):
    with sr400([(f"NE{code}", None), OK, ("NE", str(code))]) as inst:
        inst.end_of_scan = value
        assert inst.end_of_scan == value


def test_dwell_between():
    with sr400([("DT2E-3", None), OK, ("DT0", None), OK, ("DT6E1", None), OK,
                ("DT", "5E-2")]) as inst:
        inst.dwell_between = 0.002
        inst.dwell_between = 0
        inst.dwell_between = 60
        assert inst.dwell_between == pytest.approx(0.05)


@pytest.mark.parametrize("bad", [2.5e-3, 1e-3, 70.0, -1.0])
def test_dwell_between_rejects_without_rounding(bad):
    with sr400([]) as inst, pytest.raises(ValueError):
        inst.dwell_between = bad


def test_rs232_wait():
    with sr400([("SW0", None), OK]) as inst:
        inst.rs232_wait = 0
    with sr400([]) as inst, pytest.raises(ValueError):
        inst.rs232_wait = 26


def test_status_decoding():
    with sr400([("SS", "130"), ("SS", "14"), ("SS", "0")]) as inst:
        status = inst.status  # reading the status does not raise, it reports
        assert status == Status.COMMAND_ERROR | Status.DATA_READY
        assert Status.OVERFLOW not in status
        status = inst.status
        assert status == Status.DATA_READY | Status.SCAN_FINISHED | Status.OVERFLOW
        assert inst.status == Status(0)
    assert (Status.PARAMETER_CHANGED, Status.RATE_ERROR, Status.RECALL_ERROR) == (1, 16, 32)


def test_status_out_of_range_and_garbage():
    with sr400([("SS", "300")]) as inst, pytest.raises(CounterError, match="status byte"):
        _ = inst.status
    with sr400([("SS", "1#")]) as inst, pytest.raises(CounterError, match="unexpected reply"):
        _ = inst.status


def test_status_bit():
    with sr400([("SS1", "1"), ("SS7", "0")]) as inst:
        assert inst.status_bit(1) is True
        assert inst.status_bit(7) is False
    with sr400([]) as inst, pytest.raises(ValueError, match="bit"):
        inst.status_bit(8)


def test_counts_and_current():
    with sr400([("QA", "1234"), ("QB", "-1"), ("XA", "17"), ("XB", "0")]) as inst:
        assert inst.counts_a == 1234
        assert inst.counts_b == -1
        assert inst.current_a == 17
        assert inst.current_b == 0


def test_points():
    with sr400([("QA1", "5"), ("QB2000", "-1")]) as inst:
        assert inst.point_a(1) == 5
        assert inst.point_b(2000) == -1
    with sr400([]) as inst:
        for bad in (0, 2001, 1.5):
            with pytest.raises(ValueError, match="m must"):
                inst.point_a(bad)


def test_actions():
    with sr400([("CS", None), ("CH", None), OK, ("CR", None), OK, ("CL", None), OK]) as inst:
        inst.start()
        inst.stop()
        inst.reset()
        inst.clear()


def test_shutdown_stops_counting():
    with sr400([("CH", None)]) as inst:
        inst.shutdown()
        assert inst.isShutdown


# -- channels ------------------------------------------------------------------------------------
@pytest.mark.parametrize("channel, i, allowed, refused", [
    ("counter_a", 0, {"10MHz": 0, "INPUT1": 1}, ["INPUT2", "TRIG"]),
    ("counter_b", 1, {"INPUT1": 1, "INPUT2": 2}, ["10MHz", "TRIG"]),
    ("counter_t", 2, {"10MHz": 0, "INPUT2": 2, "TRIG": 3}, ["INPUT1"]),
])
def test_counter_inputs(channel, i, allowed, refused):
    pairs = []
    for code in allowed.values():
        pairs += [(f"CI{i},{code}", None), OK, (f"CI{i}", str(code))]
    with sr400(pairs) as inst:
        ch = getattr(inst, channel)
        for name in allowed:
            ch.input = name
            assert ch.input == name
        for name in refused:
            with pytest.raises(ValueError):
                ch.input = name


@pytest.mark.parametrize("channel, i", [("counter_a", 0), ("counter_b", 1), ("counter_t", 2)])
def test_discriminators(channel, i):
    with sr400([(f"DS{i},1", None), OK, (f"DS{i}", "0"),
                (f"DL{i},-0.0100", None), OK, (f"DL{i},0.3000", None), OK,
                (f"DL{i}", "-0.0500")]) as inst:
        ch = getattr(inst, channel)
        ch.discriminator_slope = "fall"
        assert ch.discriminator_slope == "rise"
        ch.discriminator_level = -0.01
        ch.discriminator_level = 0.3
        assert ch.discriminator_level == pytest.approx(-0.05)
        with pytest.raises(ValueError):
            ch.discriminator_level = 0.31


@pytest.mark.parametrize("channel, i", [("counter_a", 0), ("counter_b", 1)])
def test_gate_mode(channel, i):
    with sr400([(f"GM{i},2", None), OK, (f"GM{i}", "1")]) as inst:
        ch = getattr(inst, channel)
        ch.gate_mode = "scan"
        assert ch.gate_mode == "fixed"
        with pytest.raises(ValueError):
            ch.gate_mode = "gated"
    assert not hasattr(SR400, "gate_mode")


@pytest.mark.parametrize("channel, i", [("counter_b", 1), ("counter_t", 2)])
def test_preset_one_digit_only(channel, i):
    with sr400([(f"CP{i},1E5", None), OK, (f"CP{i},9E11", None), OK, (f"CP{i}", "2E4")]) as inst:
        ch = getattr(inst, channel)
        ch.preset = 100000
        ch.preset = 9e11
        assert ch.preset == 20000
        for bad in (12, 0, 1e12, 150):
            with pytest.raises(ValueError):
                ch.preset = bad  # never truncated silently


def test_dwell_readback():
    with sr400([("CP2", "1E5")]) as inst:
        assert inst.dwell_s == pytest.approx(0.01)


# -- dwell and configuration ------------------------------------------------------------------
def test_set_dwell_reports_achieved():
    with sr400([("CP2,1E5", None), OK, ("CP2,2E4", None), OK]) as inst:
        assert inst.set_dwell(0.012) == pytest.approx(0.01)
        assert inst.configured_dwell_s == pytest.approx(0.01)
        assert inst.set_dwell(0.0015) == pytest.approx(0.002)
        assert inst.configured_dwell_s == pytest.approx(0.002)


def test_set_dwell_rejects_before_io():
    with sr400([]) as inst, pytest.raises(ValueError, match="dwell_s"):
        inst.set_dwell(1e-9)


STANDARD = [("CM0", None), OK, ("CI0,1", None), OK, ("CI2,0", None), OK,
            ("CP2,1E5", None), OK, ("NP1", None), OK, ("NE0", None), OK]


def test_configure_counting_sequence():
    with sr400(STANDARD) as inst:
        assert inst.configure_counting(0.012) == pytest.approx(0.01)


def test_connect_sequence():
    """A bare terminator and SS first (clearing what an earlier session left), then SW0."""
    with sr400([("", None), OK, ("SW0", None), OK, *STANDARD]) as inst:
        assert inst.connect(0.01) == pytest.approx(0.01)


# -- counting ----------------------------------------------------------------------------------
def _configured(extra):
    return [*STANDARD, *extra]


def test_count_polls_until_data_ready_and_caches_preset():
    clock = FakeTime()
    pairs = _configured([
        ("CR", None), ("CS", None), ("SS", "0"), ("SS", "0"), ("SS", "6"), ("QA", "1234"),
        ("CR", None), ("CS", None), ("SS", "2"), ("QA", "99"),     # same dwell: no CP2 again
        ("CP2,2E4", None), OK, ("CR", None), ("CS", None), ("SS", "2"), ("QA", "7"),
    ])
    with sr400(pairs, sleep=clock.sleep, monotonic=clock.monotonic,
               poll_interval_s=1e-3) as inst:
        inst.configure_counting(0.01)
        assert inst.count(0.01) == 1234
        assert clock.sleeps[0] == pytest.approx(0.01)     # first waits out the period
        assert clock.sleeps[1] == pytest.approx(1e-3)     # then polls
        assert inst.count(0.012) == 99
        assert inst.count(0.0015) == 7
        assert inst.configured_dwell_s == pytest.approx(0.002)


def test_count_resets_periods_after_trace():
    pairs = _configured([
        ("NP3", None), OK, ("DT", "2E-3"), ("CR", None), ("FA", None),
        (None, "1"), (None, "2"), (None, "3"), OK,
        ("NP1", None), OK, ("CR", None), ("CS", None), ("SS", "2"), ("QA", "4"),
    ])
    with sr400(pairs) as inst:
        inst.configure_counting(0.01)
        assert inst.trace(3, 0.01).tolist() == [1, 2, 3]
        assert inst.count(0.01) == 4


def test_rate_uses_achieved_dwell():
    pairs = [("CP2,1E5", None), OK, ("NP1", None), OK,
             ("CR", None), ("CS", None), ("SS", "2"), ("QA", "1000")]
    with sr400(pairs) as inst:
        assert inst.rate(0.012) == pytest.approx(1000 / 0.01)   # not 1000 / 0.012


def test_count_overflow_raises():
    with sr400(_configured([("CR", None), ("CS", None), ("SS", "10")])) as inst:
        inst.configure_counting(0.01)
        with pytest.raises(CounterOverflowError, match="overflow"):
            inst.count(0.01)


def test_count_command_error_raises():
    with sr400(_configured([("CR", None), ("CS", None), ("SS", "128")])) as inst:
        inst.configure_counting(0.01)
        with pytest.raises(CounterCommandError, match="bit 7"):
            inst.count(0.01)


def test_count_times_out_when_data_never_ready():
    clock = FakeTime()
    polls = [("SS", "0")] * 11  # 0, 0.1, …, 1.0 s: the 11th is past 0.01 + 0.95 s
    with sr400(_configured([("CR", None), ("CS", None), *polls]), sleep=clock.sleep,
               monotonic=clock.monotonic, poll_interval_s=0.1, timeout_margin_s=0.95) as inst:
        inst.configure_counting(0.01)
        with pytest.raises(CounterTimeoutError, match="no data ready"):
            inst.count(0.01)
        assert clock.t - 100.0 <= 0.01 + 0.95 + 0.1 + 1e-9


def test_count_no_data_raises():
    with sr400(_configured([("CR", None), ("CS", None), ("SS", "2"), ("QA", "-1")])) as inst:
        inst.configure_counting(0.01)
        with pytest.raises(CounterError, match="-1"):
            inst.count(0.01)


def test_trace_streams_points():
    pairs = [("CP2,1E4", None), OK, ("NP4", None), OK, ("DT", "2E-3"), ("CR", None),
             ("FA", None), (None, "10"), (None, "11"), (None, "0"), (None, "13"), OK]
    with sr400(pairs) as inst:
        counts = inst.trace(4, 1e-3)
        assert counts.dtype == np.int64
        assert counts.tolist() == [10, 11, 0, 13]


def test_trace_rejected_fa_is_a_command_error():
    clock = FakeTime()
    pairs = [("DT0", None), OK, ("CP2,1E4", None), OK, ("NP2", None), OK, ("CR", None),
             ("FA", None), (None, ""), ("SS", "128")]
    ticks = iter([0.0, 5.0])  # the second look at the clock is past the line's deadline
    with sr400(pairs, sleep=clock.sleep, monotonic=lambda: next(ticks),
               timeout_margin_s=1.0) as inst:
        inst.dwell_between = 0
        with pytest.raises(CounterCommandError, match="FA"):
            inst.trace(2, 1e-3)


def test_trace_validates_n_periods():
    with sr400([]) as inst:
        for bad in (0, 2001, 2.5):
            with pytest.raises(ValueError, match="n_periods"):
                inst.trace(bad, 0.01)


# -- errors after set commands and on queries ------------------------------------------------------
def test_set_command_error_names_the_command():
    with sr400([("NP3", None), ("SS", "129")]) as inst:
        with pytest.raises(CounterCommandError, match="'NP3'"):
            inst.number_of_periods = 3


def test_set_overflow_is_reported():
    with sr400([("NE0", None), ("SS", "8")]) as inst, pytest.raises(CounterOverflowError):
        inst.end_of_scan = "stop"


def test_query_without_reply_and_command_error():
    with sr400([("QA", ""), ("SS", "128")]) as inst:
        with pytest.raises(CounterCommandError, match="'QA'"):
            _ = inst.counts_a


def test_query_without_reply_is_a_timeout():
    with sr400([("QA", ""), ("SS", "0")]) as inst:
        with pytest.raises(CounterTimeoutError, match="'QA'"):
            _ = inst.counts_a


def test_query_and_diagnosis_both_silent():
    with sr400([("NP", ""), ("SS", "")]) as inst:
        with pytest.raises(CounterTimeoutError, match="'NP'"):
            _ = inst.number_of_periods


@pytest.mark.parametrize("prop, command", [("counts_a", "QA"), ("counts_b", "QB"),
                                           ("current_a", "XA"), ("current_b", "XB")])
def test_garbled_count_reply(prop, command):
    with sr400([(command, "12#4")]) as inst, pytest.raises(CounterError, match="12#4"):
        getattr(inst, prop)
    with sr400([("QA7", "1.5")]) as inst, pytest.raises(CounterError, match="1.5"):
        inst.point_a(7)


# -- open_sr400 ------------------------------------------------------------------------------------
@pytest.mark.parametrize("address", ["", "localhost:50001", "ttyUSB1"])
def test_open_sr400_rejects_unknown_addresses(address):
    with pytest.raises(ValueError, match="address"):
        open_sr400(address)


def test_open_sr400_rejects_bad_timeout():
    with pytest.raises(ValueError, match="timeout_s"):
        open_sr400("socket://127.0.0.1:1", timeout_s=0)


# -- the preset rule, property-based ---------------------------------------------------------------
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@given(st.floats(min_value=1e-7, max_value=9e4, allow_nan=False, allow_infinity=False))
def test_preset_is_the_nearest_one_digit_value(dwell_s):
    preset = preset_for_dwell(dwell_s)
    assert is_one_digit(preset) and 1 <= preset <= 9e11
    ticks = dwell_s / 1e-7
    exponent = math.floor(math.log10(ticks))
    candidates = [d * 10.0**e for e in (exponent - 1, exponent, exponent + 1) for d in range(1, 10)]
    best = min(abs(c - ticks) for c in candidates if 1 <= c <= 9e11)
    assert abs(preset - ticks) <= best * (1 + 1e-9) + 1e-9 * ticks
    assert achieved_dwell(dwell_s) == pytest.approx(preset * 1e-7, rel=1e-12)
