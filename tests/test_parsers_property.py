"""Property tests (hypothesis) of the reply parsers and the emitter-list reader.

The real drivers (PIGCSController, SR400) talk through the in-process EmulatorAdapter to a
scripted device that answers every command with arbitrary bytes (well-formed replies, mutated
ones, random junk, nothing). Properties: every call returns a valid value or raises one of the
package's own exceptions (GCSError, CounterError, EmitterListError), within a bounded time.
The emitter-list reader gets arbitrary text and bytes. Settings are fixed (derandomized) and fast.
"""

from __future__ import annotations

import math
import time

import numpy as np
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from find_plugin.instruments.pi_gcs import GCSError, PIGCSController
from find_plugin.instruments.sr400 import MAX_COUNTS, SR400, CounterError, Status
from find_plugin.loops.emitter_listing import parse_emitter_list, read_emitter_list
from find_plugin.loops.emitters import MAX_NAME_LENGTH, EmitterListError
from find_plugin.sim.adapter import EmulatorAdapter
from find_plugin.sim.emulator import ByteEmulator

PROPERTY = settings(max_examples=200, derandomize=True, deadline=2000, database=None,
                    suppress_health_check=[HealthCheck.too_slow])
TIMEOUT_S = 0.005  # adapter read timeout (real time): a missing reply costs 5 ms
MAX_CALL_S = 2.0  # no single driver call may take longer


class ScriptedDevice(ByteEmulator):
    """Answers the n-th command (a terminated line or a control byte) with ``replies[n]``."""

    def __init__(self, replies: list[bytes], terminator: bytes,
                 control_bytes: bytes = b"") -> None:
        super().__init__()
        self.replies = list(replies)
        self.terminator = terminator
        self.control_bytes = control_bytes

    def _handle_input(self) -> None:
        buf = self._inbuf
        while buf:
            end = buf.find(self.terminator)
            ctrl = next((i for i, b in enumerate(buf) if b in self.control_bytes
                         and (end < 0 or i < end)), -1)
            if ctrl >= 0:
                command = bytes([buf[ctrl]])
                del buf[ctrl]
            elif end >= 0:
                command = bytes(buf[: end + len(self.terminator)])
                del buf[: end + len(self.terminator)]
            else:
                return
            self._count_command(command)
            if self.replies:
                self._reply(self.replies.pop(0))


def _mutations(good: list[bytes]) -> st.SearchStrategy[bytes]:
    """Well-formed replies, the same cut, with inserted/replaced bytes, or random junk."""
    base = st.sampled_from(good)

    def cut(data: bytes, k: int) -> bytes:
        return data[: k % (len(data) + 1)]

    def insert(data: bytes, k: int, junk: bytes) -> bytes:
        k %= len(data) + 1
        return data[:k] + junk + data[k:]

    def replace(data: bytes, k: int, byte: int) -> bytes:
        if not data:
            return bytes([byte])
        k %= len(data)
        return data[:k] + bytes([byte]) + data[k + 1:]

    index = st.integers(0, 200)
    return st.one_of(
        base, base, base,
        st.builds(cut, base, index),
        st.builds(insert, base, index, st.binary(min_size=1, max_size=8)),
        st.builds(replace, base, index, st.integers(0, 255)),
        st.binary(max_size=30),
        st.just(b""),
    )


GCS_GOOD = [b"0\n", b"7\n", b"10\n", b"1=12.5 \n2=-3.25e+00 \n3=4\n", b"1=1 \n2=0 \n3=1\n",
            b"1=0 \n2=0 \n3=0\n", b"1=0 \n2=0 \n3=0\n", b"1=100 \n2=100 \n3=100\n",
            b"1 \n2 \n3\n", b"(c)2015 Physik Instrumente (PI) GmbH & Co. KG, E-727, 1, 2\n",
            b"0\n", b"\xb1", b"\xb0", b"1=nan \n2=inf \n3=-inf\n", b"1=1e999 \n2=0 \n3=0\n",
            b"1=2 \n2=1 \n3=0\n", b"3\n", b"1=1\n", b"A=1 \n2=1 \n3=1\n"]
SR400_GOOD = [b"0\r", b"2\r", b"6\r", b"8\r", b"128\r", b"12345\r", b"-1\r", b"999999999\r",
              b"1000000000\r", b"1E5\r", b"2E-3\r", b"1\r", b"+17\r", b"1 2\r", b"\r"]


def _timed(call):
    t0 = time.monotonic()
    try:
        return call(), None
    except Exception as exc:  # noqa: BLE001 - the property inspects the type
        return None, exc
    finally:
        assert time.monotonic() - t0 < MAX_CALL_S, "a driver call did not return in time"


# -- GCS ------------------------------------------------------------------------------------

def _controller(replies: list[bytes], axes=("1", "2", "3")) -> PIGCSController:
    device = ScriptedDevice(replies, b"\n", b"\x05\x07\x18")
    adapter = EmulatorAdapter(device, TIMEOUT_S, read_termination="\n")
    return PIGCSController(adapter, name="scripted E-727", axes=axes)


def _valid_axes_dict(value, kind) -> bool:
    return (isinstance(value, dict) and sorted(value) == ["1", "2", "3"]
            and all(isinstance(v, kind) and (kind is bool or math.isfinite(v))
                    for v in value.values()))


GCS_CALLS = {
    "positions": (lambda c: c.positions(), lambda v: _valid_axes_dict(v, float)),
    "targets": (lambda c: c.targets(), lambda v: _valid_axes_dict(v, float)),
    "servo_states": (lambda c: c.servo_states(), lambda v: _valid_axes_dict(v, bool)),
    "on_target": (lambda c: c.on_target_states(), lambda v: _valid_axes_dict(v, bool)),
    "error": (lambda c: c.error, lambda v: isinstance(v, int)),
    "id": (lambda c: c.id, lambda v: isinstance(v, str)),
    "motion_mask": (lambda c: c.motion_mask(), lambda v: isinstance(v, int) and v >= 0),
    "ready": (lambda c: c.ready(), lambda v: isinstance(v, bool)),
    "halt": (lambda c: c.halt(), lambda v: v is None),
    "servo_on": (lambda c: c.set_servo(True), lambda v: v is None),
    "move": (lambda c: c.move_all({"1": 10.0, "2": 20.0}), lambda v: v is None),
    "limits": (lambda c: c.travel_limits(),
               lambda v: sorted(v) == ["1", "2", "3"] and all(
                   math.isfinite(lo) and math.isfinite(hi) for lo, hi in v.values())),
    "axis_position": (lambda c: c.axis("2").position,
                      lambda v: isinstance(v, float) and math.isfinite(v)),
    "axis_servo": (lambda c: c.axis("1").servo, lambda v: isinstance(v, bool)),
    "axis_on_target": (lambda c: c.axis("3").on_target, lambda v: isinstance(v, bool)),
    "axis_target": (lambda c: c.axis("1").target,
                    lambda v: isinstance(v, float) and math.isfinite(v)),
    "wait": (lambda c: c.wait_until_on_target(0.02, poll_s=0.005),
             lambda v: isinstance(v, bool)),
}


def _refused_target(exc: BaseException) -> bool:
    """move_all refuses (ValueError naming axis and range, nothing sent) a target outside the
    limits the controller reported: a legitimate answer to junk limits."""
    return type(exc) is ValueError and "outside the travel range" in str(exc)


@PROPERTY
@given(st.lists(st.sampled_from(sorted(GCS_CALLS)), min_size=1, max_size=4),
       st.lists(_mutations(GCS_GOOD), max_size=25))
# replies that once passed as values (fixed in pi_gcs.py): non-finite or odd numbers, flags
@example(["positions"], [b"1=nan \n2=inf \n3=-inf\n"])
@example(["targets"], [b"1=1e999 \n2=0 \n3=0\n"])
@example(["limits"], [b"1=0 \n2=0 \n3=0\n", b"1=1_0 \n2=100 \n3=100\n"])
@example(["axis_position"], [b"2=nan\n"])
@example(["axis_on_target"], [b"3=5\n"])
@example(["axis_servo"], [b"1=-1\n"])
def test_gcs_driver_returns_valid_values_or_raises_gcs_errors(calls, replies):
    controller = _controller(replies)
    for name in calls:
        call, valid = GCS_CALLS[name]
        value, exc = _timed(lambda call=call: call(controller))
        if exc is None:
            assert valid(value), f"{name} returned {value!r}"
        else:
            assert isinstance(exc, GCSError) or (name == "move" and _refused_target(exc)), (
                f"{name} raised {type(exc).__name__}: {exc}")


@PROPERTY
@example([b"1 \n1\n"])  # duplicate axis ids once raised a plain ValueError
@given(st.lists(_mutations([b"1 \n2 \n3\n", b"A \nB\n", b"1\n", b"1 \n1\n", b" \n\n",
                            b"x y \nz\n"]), max_size=4))
def test_gcs_connect_reads_axis_ids_or_raises_gcs_errors(replies):
    controller = _controller(replies, axes=None)
    value, exc = _timed(controller.connect)
    if exc is None:
        assert isinstance(value, tuple) and value and len(set(value)) == len(value)
        assert all(a and " " not in a for a in value)
    else:
        assert isinstance(exc, GCSError), f"{type(exc).__name__}: {exc}"


# -- SR400 ----------------------------------------------------------------------------------

def _sr400(replies: list[bytes]) -> SR400:
    device = ScriptedDevice(replies, b"\r")
    adapter = EmulatorAdapter(device, TIMEOUT_S, read_termination="\r", write_termination="\r")
    return SR400(adapter, name="scripted SR400", poll_interval_s=1e-3, timeout_margin_s=0.02)


def _valid_counts(v) -> bool:
    return isinstance(v, int) and 0 <= v <= MAX_COUNTS


SR400_CALLS = {
    "count": (lambda s: s.count(1e-3), _valid_counts),
    "rate": (lambda s: s.rate(1e-3),
             lambda v: isinstance(v, float) and 0 <= v <= MAX_COUNTS / 1e-3),
    "status": (lambda s: s.status, lambda v: isinstance(v, Status) and 0 <= int(v) <= 255),
    "status_bit": (lambda s: s.status_bit(1), lambda v: isinstance(v, bool)),
    "qa": (lambda s: s.counts_a, lambda v: isinstance(v, int) and -1 <= v <= MAX_COUNTS),
    "point": (lambda s: s.point_a(2), lambda v: isinstance(v, int) and -1 <= v <= MAX_COUNTS),
    "trace": (lambda s: s.trace(3, 1e-3),
              lambda v: isinstance(v, np.ndarray) and v.shape == (3,)
              and bool(np.all((v >= 0) & (v <= MAX_COUNTS)))),
    "set_dwell": (lambda s: s.set_dwell(0.01), lambda v: v == 0.01),
    "configure": (lambda s: s.configure_counting(0.002), lambda v: v == 0.002),
    "dwell_between": (lambda s: s.dwell_between,
                      lambda v: isinstance(v, float) and (v == 0 or 2e-3 <= v <= 60)),
}


@PROPERTY
@given(st.lists(st.sampled_from(sorted(SR400_CALLS)), min_size=1, max_size=3),
       st.lists(_mutations(SR400_GOOD), max_size=25))
# replies that once passed as values or raised ValueError (fixed in sr400.py)
@example(["dwell_between"], [b"128\r"])
@example(["dwell_between"], [b"1 2\r"])
@example(["point"], [b"1000000000\r"])
@example(["qa"], [b"-2\r"])
@example(["trace"], [b"0\r", b"0\r", b"0\r", b"1000000000\r", b"1\r", b"2\r", b"0\r"])
def test_sr400_driver_returns_valid_values_or_raises_counter_errors(calls, replies):
    sr400 = _sr400(replies)
    for name in calls:
        call, valid = SR400_CALLS[name]
        value, exc = _timed(lambda call=call: call(sr400))
        if exc is None:
            assert valid(value), f"{name} returned {value!r}"
        else:
            assert isinstance(exc, CounterError), f"{name} raised {type(exc).__name__}: {exc}"


# -- emitter lists --------------------------------------------------------------------------

LIMITS = ((0.0, 0.0, 0.0), (100.0, 100.0, 100.0))
_cells = st.one_of(st.sampled_from(["name", "x_um", "y_um", "z_um", "x", "12.5", "-1", "1e2",
                                    "nan", "inf", "E1", "E1", "#c", '"q"', "", " ", "150",
                                    "1_0", "0x10", "１２"]),
                   st.text(max_size=8))
_lines = st.lists(_cells, min_size=1, max_size=5).map(",".join)
_texts = st.one_of(
    st.lists(_lines, max_size=8).map(lambda ls: "\n".join(["name,x_um,y_um,z_um", *ls])),
    st.lists(_lines, max_size=8).map("\r".join),
    st.text(max_size=200),
)


def _check_targets(targets) -> None:
    names = [t.name for t in targets]
    assert targets and len(set(names)) == len(names)
    for t in targets:
        assert t.name and len(t.name) <= MAX_NAME_LENGTH and "," not in t.name
        assert '"' not in t.name and not t.name.startswith("#")
        assert t.name == t.name.strip() and all(c.isprintable() or c == " " for c in t.name)
        p = np.array(t.position_um)
        assert p.shape == (3,) and np.all(np.isfinite(p))
        assert np.all(p >= LIMITS[0]) and np.all(p <= LIMITS[1])
        assert t.line >= 2


@PROPERTY
@given(_texts)
def test_emitter_list_text_parses_to_valid_targets_or_raises_list_errors(text):
    t0 = time.monotonic()
    try:
        targets = parse_emitter_list(text, LIMITS)
    except EmitterListError as exc:
        assert exc.field and exc.line >= 0 and str(exc)
    else:
        _check_targets(targets)
    assert time.monotonic() - t0 < MAX_CALL_S


@settings(PROPERTY, max_examples=100)
@given(st.one_of(st.binary(max_size=300),
                 _texts.map(lambda t: t.encode("utf-8", "surrogatepass")),
                 _texts.map(lambda t: t.encode("utf-16"))))
def test_emitter_list_file_bytes_read_to_valid_targets_or_raise_list_errors(tmp_path_factory,
                                                                           content):
    path = tmp_path_factory.mktemp("lists") / "emitters.csv"
    path.write_bytes(content)
    try:
        targets = read_emitter_list(path, LIMITS)
    except EmitterListError as exc:
        assert str(path) in str(exc)
    else:
        _check_targets(targets)
