"""Byte-exact protocol tests of the PI GCS 2.0 driver with pymeasure's expected_protocol.

The driver writes its own LF and reads raw bytes, so every pair here is the exact bytes on the
wire: commands end with b"\\n", replies carry their LFs, #5/#7/#24 are single bytes.
"""

from __future__ import annotations

import inspect

import pytest
from pymeasure.test import expected_protocol

from find_plugin.instruments.gcs_stage import GCSStage
from find_plugin.instruments.pi_gcs import (
    GCS_ERROR_TEXT,
    GCSError,
    GCSReplyError,
    GCSTimeoutError,
    PIGCSAxis,
    PIGCSController,
)

IDN = b"(c)2015 Physik Instrumente (PI) GmbH & Co. KG, E-727, 0116044408, 13.21.00.09"
AXES = {"axes": ("1", "2", "3")}  # skip SAI? in most tests
LIMITS_1 = [(b"TMN? 1\n", b"1=0.000000000e+00\n"), (b"TMX? 1\n", b"1=1.000000000e+02\n")]
LIMITS_123 = [
    (b"TMN? 1 2 3\n", b"1=0.000000000e+00 \n2=0.000000000e+00 \n3=0.000000000e+00\n"),
    (b"TMX? 1 2 3\n", b"1=1.000000000e+02 \n2=1.000000000e+02 \n3=1.000000000e+02\n"),
]
OK = (b"ERR?\n", b"0\n")


def gcs(pairs, **kwargs):
    kwargs = {**AXES, **kwargs}
    return expected_protocol(PIGCSController, pairs, **kwargs)


# -- conformance ----------------------------------------------------------------------------------
def test_init_does_not_communicate_and_sets_name():
    with expected_protocol(PIGCSController, [], name="my stage") as ctrl:
        assert ctrl.name == "my stage"
        assert ctrl.SCPI is False
    with expected_protocol(PIGCSController, []) as ctrl:
        assert ctrl.name == "PI GCS 2.0 controller"


@pytest.mark.parametrize("cls", [PIGCSController, PIGCSAxis])
def test_property_docstrings_start_with_control_measure_get_set(cls):
    for name, member in inspect.getmembers(cls, lambda m: isinstance(m, property)):
        if name in ("complete", "status", "options", "next_error"):  # pymeasure's SCPI stubs
            continue
        doc = (member.__doc__ or "").strip()
        assert doc.split(" ", 1)[0] in ("Control", "Measure", "Get", "Set"), (name, doc)


def test_string_adapter_gets_interface_defaults(monkeypatch):
    captured = {}

    class FakeVISA:
        def __init__(self, resource, **kwargs):
            captured.update(kwargs, resource=resource)

    monkeypatch.setattr("pymeasure.instruments.instrument.VISAAdapter", FakeVISA)
    PIGCSController("ASRL/dev/ttyUSB0::INSTR", axes=("1",), timeout=250)
    assert captured["resource"] == "ASRL/dev/ttyUSB0::INSTR"
    assert captured["asrl"] == {"baud_rate": 115200, "data_bits": 8, "parity": 0,
                                "stop_bits": 10}
    assert captured["write_termination"] == "\n" and captured["read_termination"] == "\n"
    assert captured["timeout"] == 250


# -- controller-level queries ---------------------------------------------------------------------
def test_id():
    with gcs([(b"*IDN?\n", IDN + b"\n")]) as ctrl:
        assert ctrl.id == IDN.decode()


def test_syntax_version():
    with gcs([(b"CSV?\n", b"2.0\n")]) as ctrl:
        assert ctrl.syntax_version == "2.0"


def test_error_property_reads_and_returns_code():
    with gcs([(b"ERR?\n", b"10\n")]) as ctrl:
        assert ctrl.error == 10


def test_error_property_refuses_garbled_code():
    with gcs([(b"ERR?\n", b"1#\n")]) as ctrl, pytest.raises(GCSReplyError):
        _ = ctrl.error


def test_connect_reads_sai_and_creates_axes():
    with expected_protocol(PIGCSController, [(b"SAI?\n", b"1 \n2 \n3\n")]) as ctrl:
        assert ctrl.connect() == ("1", "2", "3")
        assert ctrl.connect() == ("1", "2", "3")  # only once
        assert isinstance(ctrl.axis_2, PIGCSAxis)
        assert ctrl.axis("3") is ctrl.axis_channels["3"]
        with pytest.raises(ValueError, match="unknown axis '4'"):
            ctrl.axis("4")


def test_lazy_connect_on_first_axis_use():
    with expected_protocol(PIGCSController, [(b"SAI?\n", b"A \nB\n"),
                                             (b"POS? B\n", b"B=1.5\n")]) as ctrl:
        assert ctrl.axis_B.position == 1.5
        assert ctrl.axis_ids == ("A", "B")


def test_explicit_axes_skip_sai():
    with gcs([]) as ctrl:
        assert ctrl.axis_ids == ("1", "2", "3")


def test_positions_reads_multiline_reply():
    reply = b"1=1.883246040e+01 \n2=1.747353172e+01 \n3=0.000000000e+00\n"
    with gcs([(b"POS? 1 2 3\n", reply)]) as ctrl:
        assert ctrl.positions() == {"1": 18.8324604, "2": 17.47353172, "3": 0.0}


def test_positions_reply_split_over_several_reads():
    with gcs([(b"POS? 1 3\n", b"1=11.0000 \n"), (None, b"3=-8.45709419e+01\n")]) as ctrl:
        assert ctrl.positions(["1", "3"]) == {"1": 11.0, "3": -84.5709419}


def test_positions_with_wrong_axes_is_a_reply_error():
    with gcs([(b"POS? 1 2\n", b"1=1.0 \n3=2.0\n")]) as ctrl, pytest.raises(GCSReplyError):
        ctrl.positions(["1", "2"])


def test_positions_unknown_axis_is_refused_locally():
    with gcs([]) as ctrl, pytest.raises(ValueError, match="unknown axis '9'"):
        ctrl.positions(["9"])


def test_targets():
    with gcs([(b"MOV? 1 2\n", b"1=1.0e+01 \n2=2.05e+01\n")]) as ctrl:
        assert ctrl.targets(["1", "2"]) == {"1": 10.0, "2": 20.5}


def test_servo_states_and_set_servo():
    with gcs([(b"SVO? 1 2 3\n", b"1=1 \n2=0 \n3=1\n"),
              (b"SVO 1 1 2 1 3 1\n", None), OK,
              (b"SVO 2 0\n", None), OK]) as ctrl:
        assert ctrl.servo_states() == {"1": True, "2": False, "3": True}
        ctrl.set_servo(True)
        ctrl.set_servo(False, ["2"])


def test_on_target_states_and_all():
    with gcs([(b"ONT? 1 2 3\n", b"1=1 \n2=0 \n3=1\n"),
              (b"ONT? 1 2 3\n", b"1=1 \n2=1 \n3=1\n")]) as ctrl:
        assert ctrl.on_target_states() == {"1": True, "2": False, "3": True}
        assert ctrl.on_target_all() is True


def test_on_target_garbled_flag_is_a_reply_error():
    with gcs([(b"ONT? 1\n", b"1=#\n")]) as ctrl, pytest.raises(GCSReplyError):
        ctrl.on_target_all(["1"])


# -- moves ----------------------------------------------------------------------------------------
def test_move_all_is_one_mov_line_then_err():
    with gcs([*LIMITS_123, (b"MOV 1 10 2 20.5 3 99.25\n", None), OK]) as ctrl:
        ctrl.move_all({"1": 10, "2": 20.5, "3": 99.25})


def test_limits_are_read_once():
    with gcs([*LIMITS_123, (b"MOV 1 10 2 20 3 30\n", None), OK,
              (b"MOV 1 11 2 21 3 31\n", None), OK]) as ctrl:
        ctrl.move_all({"1": 10, "2": 20, "3": 30})
        ctrl.move_all({"1": 11, "2": 21, "3": 31})
        assert ctrl.travel_limits() == {a: (0.0, 100.0) for a in "123"}


def test_refresh_limits_reads_again():
    with gcs([*LIMITS_1, *LIMITS_1]) as ctrl:
        assert ctrl.axis_1.limits == (0.0, 100.0)
        ctrl.refresh_limits()
        assert ctrl.travel_limits(["1"]) == {"1": (0.0, 100.0)}


def test_move_all_out_of_range_sends_nothing():
    with gcs(LIMITS_123) as ctrl:
        with pytest.raises(ValueError, match=r"axis '2' = 120.0 µm .*\[0.0, 100.0\]"):
            ctrl.move_all({"1": 10, "2": 120, "3": 30})


def test_move_all_refuses_nan_and_empty():
    with gcs(LIMITS_1) as ctrl:
        with pytest.raises(ValueError, match="axis '1'"):
            ctrl.move_all({"1": float("nan")})
        with pytest.raises(ValueError, match="targets_um"):
            ctrl.move_all({})


def test_move_all_controller_error_raises_gcserror():
    with gcs([*LIMITS_1, (b"MOV 1 12\n", None), (b"ERR?\n", b"5\n")]) as ctrl:
        with pytest.raises(GCSError) as info:
            ctrl.move_all({"1": 12})
    err = info.value
    assert (err.code, err.text, err.command) == (5, GCS_ERROR_TEXT[5], "MOV 1 12")
    assert str(err) == ("GCS error 5 (unallowable move on unreferenced axis or servo off) "
                        "after 'MOV 1 12'")


def test_gcserror_message_format():
    err = GCSError(7, "MOV 1 120")
    assert str(err) == "GCS error 7 (position out of limits) after 'MOV 1 120'"
    assert err.code == 7 and err.text == "position out of limits" and err.command == "MOV 1 120"


# -- axis properties ------------------------------------------------------------------------------
def test_axis_position():
    with gcs([(b"POS? 2\n", b"2=1.747353172e+01\n")]) as ctrl:
        assert ctrl.axis_2.position == pytest.approx(17.47353172)


def test_axis_position_garbled_value_raises():
    with gcs([(b"POS? 1\n", b"1=1.7#7e+01\n")]) as ctrl, pytest.raises(GCSReplyError):
        _ = ctrl.axis_1.position


def test_axis_target_get():
    with gcs([(b"MOV? 3\n", b"3=2.500000000e+01\n")]) as ctrl:
        assert ctrl.axis_3.target == 25.0


def test_axis_target_set_checks_limits_then_err():
    with gcs([*LIMITS_1, (b"MOV 1 42.125\n", None), OK]) as ctrl:
        ctrl.axis_1.target = 42.125


def test_axis_target_out_of_range_names_axis_value_range():
    with gcs(LIMITS_1) as ctrl:
        with pytest.raises(ValueError) as info:
            ctrl.axis_1.target = -0.5
    assert "'1'" in str(info.value) and "-0.5" in str(info.value)
    assert "[0.0, 100.0]" in str(info.value)


def test_axis_move_relative():
    with gcs([(b"MOV? 3\n", b"3=5.0e+01\n"), (b"TMN? 3\n", b"3=0\n"), (b"TMX? 3\n", b"3=100\n"),
              (b"MVR 3 -0.25\n", None), OK]) as ctrl:
        ctrl.axis_3.move_relative(-0.25)


def test_axis_move_relative_out_of_range_sends_no_mvr():
    with gcs([(b"MOV? 1\n", b"1=9.99e+01\n"), *LIMITS_1]) as ctrl:
        with pytest.raises(ValueError, match="axis '1'"):
            ctrl.axis_1.move_relative(0.5)


def test_axis_servo_get_set():
    with gcs([(b"SVO? 1\n", b"1=1\n"), (b"SVO 1 0\n", None), OK]) as ctrl:
        assert ctrl.axis_1.servo is True
        ctrl.axis_1.servo = False


def test_axis_servo_set_error_raises():
    with gcs([(b"SVO 2 1\n", None), (b"ERR?\n", b"200\n")]) as ctrl:
        with pytest.raises(GCSError) as info:
            ctrl.axis_2.servo = True
    assert info.value.code == 200 and info.value.command == "SVO 2 1"


def test_axis_servo_rejects_other_values():
    with gcs([]) as ctrl, pytest.raises(ValueError):
        ctrl.axis_1.servo = 2


def test_axis_on_target():
    with gcs([(b"ONT? 1\n", b"1=0\n"), (b"ONT? 1\n", b"1=1\n")]) as ctrl:
        assert ctrl.axis_1.on_target is False
        assert ctrl.axis_1.on_target is True


def test_axis_velocity_get_set():
    with gcs([(b"VEL? 1\n", b"1=1.000000000e+03\n"), (b"VEL 1 1000\n", None), OK,
              (b"VEL 1 1000000000\n", None), (b"ERR?\n", b"8\n")]) as ctrl:
        assert ctrl.axis_1.velocity == 1000.0
        ctrl.axis_1.velocity = 1000
        with pytest.raises(GCSError) as info:
            ctrl.axis_1.velocity = 1e9
    assert info.value.code == 8


def test_axis_velocity_refuses_nan():
    with gcs([]) as ctrl, pytest.raises(ValueError):
        ctrl.axis_1.velocity = float("nan")


def test_axis_stage_type_latin1():
    with gcs([(b"CST? 1\n", b"1=P-561.3CD\n"), (b"CST? 2\n", b"2=P-561 \xb5\n")]) as ctrl:
        assert ctrl.axis_1.stage_type == "P-561.3CD"
        assert ctrl.axis_2.stage_type == "P-561 µ"


def test_axis_limits():
    with gcs([(b"TMN? 2\n", b"2=-1.0e+00\n"), (b"TMX? 2\n", b"2=1.01e+02\n")]) as ctrl:
        assert ctrl.axis_2.low_limit == -1.0
        assert ctrl.axis_2.high_limit == 101.0


# -- waiting --------------------------------------------------------------------------------------
class FakeClock:
    def __init__(self):
        self.t = 0.0
        self.sleeps = []

    def now(self):
        return self.t

    def sleep(self, dt):
        self.sleeps.append(dt)
        self.t += dt


def test_wait_until_on_target_polls_until_true():
    clock = FakeClock()
    with gcs([(b"ONT? 1 2 3\n", b"1=0 \n2=1 \n3=1\n"), (b"ONT? 1 2 3\n", b"1=1 \n2=1 \n3=1\n")]
             ) as ctrl:
        assert ctrl.wait_until_on_target(1.0, poll_s=0.01, sleep=clock.sleep,
                                         monotonic=clock.now) is True
    assert clock.sleeps == [0.01]


def test_wait_until_on_target_times_out():
    clock = FakeClock()
    with gcs([(b"ONT? 1\n", b"1=0\n")] * 3) as ctrl:
        assert ctrl.wait_until_on_target(0.04, poll_s=0.02, sleep=clock.sleep,
                                         monotonic=clock.now, axes=["1"]) is False
    assert clock.sleeps == pytest.approx([0.02, 0.02])


def test_wait_until_on_target_sleeps_at_most_1s_between_should_stop_checks():
    clock = FakeClock()
    checks = []

    def should_stop():
        checks.append(clock.t)
        return len(checks) > 2

    with gcs([(b"ONT? 1\n", b"1=0\n")] * 2) as ctrl:
        assert ctrl.wait_until_on_target(100.0, should_stop, poll_s=5.0, sleep=clock.sleep,
                                         monotonic=clock.now, axes=["1"]) is False
    assert clock.sleeps == [1.0, 1.0] and checks == [0.0, 1.0, 2.0]


def test_wait_until_on_target_validates_arguments():
    with gcs([]) as ctrl:
        with pytest.raises(ValueError, match="timeout_s"):
            ctrl.wait_until_on_target(-1)
        with pytest.raises(ValueError, match="poll_s"):
            ctrl.wait_until_on_target(1, poll_s=0)


# -- stop, halt and single-byte commands ----------------------------------------------------------
def test_halt_clears_expected_error_10():
    with gcs([(b"HLT\n", None), (b"ERR?\n", b"10\n"), (b"HLT 1 3\n", None), OK]) as ctrl:
        ctrl.halt()
        ctrl.halt(["1", "3"])


def test_halt_other_error_raises():
    with gcs([(b"HLT\n", None), (b"ERR?\n", b"215\n")]) as ctrl:
        with pytest.raises(GCSError) as info:
            ctrl.halt()
    assert info.value.code == 215


def test_stop():
    with gcs([(b"STP\n", None), (b"ERR?\n", b"10\n")]) as ctrl:
        ctrl.stop()


def test_stop_all_is_single_byte_0x18():
    with gcs([(b"\x18", None), (b"ERR?\n", b"10\n")]) as ctrl:
        ctrl.stop_all()


def test_motion_status_is_single_byte_0x05():
    with gcs([(b"\x05", b"5\n"), (b"\x05", b"0\n")]) as ctrl:
        assert ctrl.motion_status() == {"1": True, "2": False, "3": True}
        assert ctrl.motion_mask() == 0


def test_motion_mask_garbled_raises():
    with gcs([(b"\x05", b"#\n")]) as ctrl, pytest.raises(GCSReplyError):
        ctrl.motion_mask()


def test_ready_is_single_byte_0x07():
    with gcs([(b"\x07", b"\xb1"), (b"\x07", b"\xb0")]) as ctrl:
        assert ctrl.ready() is True
        assert ctrl.ready() is False


def test_ready_tolerates_an_lf_after_the_byte():
    # the LF (if the controller sends one) is read ahead of the next reply and dropped
    with gcs([(b"\x07", b"\xb1"), (b"CSV?\n", b"\n2.0\n")]) as ctrl:
        assert ctrl.ready() is True
        assert ctrl.syntax_version == "2.0"


def test_ready_garbled_raises():
    with gcs([(b"\x07", b"#")]) as ctrl, pytest.raises(GCSReplyError):
        ctrl.ready()


# -- errors and timeouts --------------------------------------------------------------------------
def test_check_errors():
    with gcs([OK, (b"ERR?\n", b"24\n")]) as ctrl:
        assert ctrl.check_errors() == []
        with pytest.raises(GCSError) as info:
            ctrl.check_errors()
    assert info.value.code == 24 and info.value.text == "incorrect number of parameters"


def test_timed_out_query_asks_err_and_raises_that_code():
    # b"" is what pyserial returns on a timeout
    with gcs([(b"POS? 1\n", b""), (b"ERR?\n", b"15\n")]) as ctrl:
        with pytest.raises(GCSError) as info:
            _ = ctrl.axis_1.position
    assert (info.value.code, info.value.command) == (15, "POS? 1")
    assert info.value.text == "invalid axis identifier"


def test_timed_out_query_with_no_latched_error_is_timeout():
    with gcs([(b"CSV?\n", b""), OK]) as ctrl:
        with pytest.raises(GCSTimeoutError) as info:
            _ = ctrl.syntax_version
    assert info.value.code == -1 and isinstance(info.value, TimeoutError)


def test_timed_out_query_and_timed_out_err():
    with gcs([(b"CSV?\n", b""), (b"ERR?\n", b"")], connection_methods={}) as ctrl:
        with pytest.raises(GCSTimeoutError, match="no reply to ERR"):
            _ = ctrl.syntax_version


def test_incomplete_line_then_timeout_asks_err():
    with gcs([(b"POS? 1\n", b"1=5.0"), (None, b""), (b"ERR?\n", b"0\n")]) as ctrl:
        with pytest.raises(GCSTimeoutError, match="incomplete reply"):
            _ = ctrl.axis_1.position


def test_unknown_command_via_query():
    with gcs([(b"FOO?\n", b""), (b"ERR?\n", b"2\n")]) as ctrl:
        with pytest.raises(GCSError) as info:
            ctrl.query("FOO?")
    assert info.value.code == 2 and info.value.command == "FOO?"


def test_send_and_query_latin1():
    with gcs([(b"DCO 1 1\n", None), OK, (b"PUN? 1\n", b"1=\xb5m\n")]) as ctrl:
        ctrl.send("DCO 1 1")
        assert ctrl.query("PUN? 1") == ["1=µm"]


# -- GCSStage on the protocol ---------------------------------------------------------------------
def test_stage_axis_map_orders_xyz():
    with gcs([(b"POS? 2 3 1\n", b"2=1 \n3=2 \n1=3\n"),
              (b"MOV? 2 3 1\n", b"2=4 \n3=5 \n1=6\n")]) as ctrl:
        stage = GCSStage(ctrl, axis_map={"x": "2", "y": "3", "z": "1"})
        assert stage.position_um().tolist() == [1.0, 2.0, 3.0]
        assert stage.target_um().tolist() == [4.0, 5.0, 6.0]


def test_stage_move_limits_halt_servo():
    with gcs([*LIMITS_123, (b"MOV 1 1 2 2 3 3\n", None), OK,
              (b"SVO? 1 2 3\n", b"1=1 \n2=1 \n3=0\n"),
              (b"SVO 1 1 2 1 3 1\n", None), OK,
              (b"HLT 1 2 3\n", None), (b"ERR?\n", b"10\n")]) as ctrl:
        stage = GCSStage(ctrl)
        lower, upper = stage.limits_um()
        assert lower.tolist() == [0, 0, 0] and upper.tolist() == [100, 100, 100]
        stage.move_to_um([1, 2, 3])
        with pytest.raises(ValueError, match="axis '3'"):
            stage.move_to_um([1, 2, 100.5])
        with pytest.raises(ValueError, match="position_um"):
            stage.move_to_um([1, 2])
        assert stage.servo_on() is False
        stage.enable_servo()
        stage.halt()


def test_stage_wait_uses_injected_clock():
    clock = FakeClock()
    with gcs([(b"ONT? 1 2 3\n", b"1=0 \n2=0 \n3=0\n"), (b"ONT? 1 2 3\n", b"1=1 \n2=1 \n3=1\n")]
             ) as ctrl:
        stage = GCSStage(ctrl, sleep=clock.sleep, monotonic=clock.now, poll_s=0.004)
        assert stage.wait_on_target(1.0) is True
    assert clock.sleeps == [0.004]


def test_stage_rejects_bad_axis_map():
    with gcs([]) as ctrl:
        with pytest.raises(ValueError, match="axis_map"):
            GCSStage(ctrl, axis_map={"x": "1", "y": "1", "z": "3"})
        with pytest.raises(ValueError, match="axis_map"):
            GCSStage(ctrl, axis_map={"x": "1", "y": "2"})
        with pytest.raises(ValueError, match="does not have"):
            GCSStage(ctrl, axis_map={"x": "1", "y": "2", "z": "9"}).position_um()
