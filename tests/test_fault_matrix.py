"""The fault matrix: every fault x every procedure, headless on the simulator through the
real drivers (in-process adapters), the fault armed at a chosen command of the run.

For each cell: the outcome is recorded (CSV Status / Outcome / Reason, or the HeadlessRunError
status), the stage ended inside travel and box and is not moving, the CSV is valid (loads, every
line complete), the E-727 emulator's whole ``moves_log`` stayed inside the bounding box, and no
gap between two ``should_stop()`` polls exceeded 1 s. Transport-level pieces (TCP reconnect, the
server's client hand-over, rows on disk as they are produced) are tested at the end.
"""

from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from pymeasure.experiment import Procedure, Results

from find_plugin.loops import columns as C
from find_plugin.procedures.focus import FocusProcedure
from find_plugin.procedures.headless import HeadlessRunError, run_headless
from find_plugin.procedures.survey import SurveyProcedure
from find_plugin.procedures.track import TrackProcedure
from find_plugin.sim.microscope import at_command, fault_next_reply
from find_plugin.sim.scenarios import make_scenario

TRAVEL = (0.0, 100.0)
FOCUS_BOX_UM = 1.0
TRACK_BOX_UM = 2.0
SURVEY_BOX_UM = 1.0
TRANSIT_STEP_UM = 10.0
N_SURVEY = 3
FOCUS_ITERATIONS = 20
#: The longest allowed time between two should_stop() polls (s).
MAX_POLL_GAP_S = 1.0


# -- procedures with a fault hook ------------------------------------------------------------
class _Hooked:
    """Mix-in: ``arm(hw)`` is called on the opened hardware; should_stop() polls are timed."""

    arm = None

    abort_requested = False

    def open(self):
        hw = super().open()
        hw.procedure = self
        self.opened_hardware = hw
        if self.arm is not None:
            self.arm(hw)
        return hw

    def startup(self):
        polled = self.should_stop
        self.poll_times: list[float] = []

        def timed() -> bool:
            self.poll_times.append(time.monotonic())
            return self.abort_requested or polled()

        self.should_stop = timed
        if getattr(self, "row_hook", None) is not None:  # the worker's emit is set by now
            self.row_hook(self)
        super().startup()

    def max_poll_gap_s(self) -> float:
        t = np.asarray(self.poll_times)
        return float(np.max(np.diff(t))) if t.size > 1 else 0.0


class HookedFocus(_Hooked, FocusProcedure):
    pass


class HookedTrack(_Hooked, TrackProcedure):
    pass


class HookedSurvey(_Hooked, SurveyProcedure):
    pass


def _emitter_file(tmp_path: Path) -> Path:
    text = make_scenario("field", 0).emitter_list_csv().splitlines()
    path = tmp_path / "emitters.csv"
    path.write_text("\n".join(text[:N_SURVEY + 1]) + "\n", encoding="utf-8")
    return path


def make_procedure(kind: str, tmp_path: Path):
    """Short runs: a focus of 20 iterations, 2.5 simulated s of tracking, 3 emitters."""
    if kind == "focus":
        return HookedFocus(seed=3, max_iterations=FOCUS_ITERATIONS, stop_when_focused=False,
                           box_half_size=FOCUS_BOX_UM)
    if kind == "track":
        return HookedTrack(scenario="default", seed=3, duration=2.5, max_refocus=1,
                           lost_iterations=3, box_half_size=TRACK_BOX_UM)
    return HookedSurvey(seed=0, emitter_file=str(_emitter_file(tmp_path)), max_iterations=12,
                        trace_periods=10, box_half_size=SURVEY_BOX_UM,
                        transit_step=TRANSIT_STEP_UM)


# -- faults -------------------------------------------------------------------------------------
def _once(emulator, k, attribute, value):
    """Apply ``emulator.faults.<attribute> = value`` to the first reply at/after command k."""
    at_command(emulator, k, lambda: fault_next_reply(emulator, attribute, value))


def _byte_fault(attribute, value):
    def arm(hw, k_stage, k_counter):
        _once(hw.microscope.stage_emulator, k_stage, attribute, value)
        _once(hw.microscope.counter_emulator, k_counter, attribute, value)
    return arm


def _stage_action(action):
    def arm(hw, k_stage, k_counter):
        at_command(hw.microscope.stage_emulator, k_stage, lambda: action(hw.microscope))
    return arm


def _counter_action(action):
    def arm(hw, k_stage, k_counter):
        at_command(hw.microscope.counter_emulator, k_counter, lambda: action(hw.microscope))
    return arm


def _disconnect(m):
    m.stage_emulator.faults.disconnect_after = 0


FAULTS = {
    "dropped reply": _byte_fault("drop_reply", 1.0),
    "delayed reply": _byte_fault("delay_s", 0.5),  # > the 0.2 s read timeout
    "garbled reply": _byte_fault("garble", 1.0),
    "latched GCS error": _stage_action(lambda m: m.stage_emulator.inject_error(7)),
    "servo off": _stage_action(lambda m: m.stage_emulator.set_servo("2", False)),
    "counter overflow": _counter_action(lambda m: m.counter_emulator.inject_overflow()),
    "over-rate": _stage_action(lambda m: m.scale_brightness(100.0)),  # 20 Mcps > 5 Mcps
    "disconnect": _stage_action(_disconnect),
    "counter disconnect": _counter_action(
        lambda m: setattr(m.counter_emulator.faults, "disconnect_after", 0)),
    # the user presses Abort (should_stop() becomes true) mid-run
    "abort": lambda hw, k_stage, k_counter: at_command(
        hw.microscope.stage_emulator, k_stage,
        lambda: setattr(hw.procedure, "abort_requested", True)),
    # every stage reply lost from then on (a controller that hangs): recovery cannot help
    "dead link": _stage_action(lambda m: setattr(m.stage_emulator.faults, "drop_reply", 1.0)),
    "bleaching": _stage_action(lambda m: m.bleach_emitter(_current_emitter(m))),
    "emitter lost": _stage_action(lambda m: m.displace_emitter(_current_emitter(m),
                                                               (3.0, 0.0, 0.0))),
}

SURVIVED = {"focus": {"focused"}, "track": {"finished"}, "survey": {"focused"}}
#: Expected recorded outcome per cell: a set of final statuses (focus/track) or of the
#: outcomes of the emitters after the fault (survey); "FAILED" = HeadlessRunError, no row for
#: the emitter in progress (a resume redoes it).
EXPECTED = {
    "dropped reply": SURVIVED,
    "delayed reply": SURVIVED,
    "garbled reply": SURVIVED,
    "latched GCS error": SURVIVED,
    "servo off": {"focus": {"not focused"}, "track": {"motion refused"}, "survey": "FAILED"},
    "counter overflow": {"focus": {"not focused"}, "track": {"detector overload"},
                         "survey": {"not focused"}},
    "over-rate": {"focus": {"not focused"}, "track": {"detector overload"},
                  "survey": {"not focused"}},
    "disconnect": {"focus": {"error"}, "track": {"error"}, "survey": "FAILED"},
    "counter disconnect": {"focus": {"error"}, "track": {"error"}, "survey": "FAILED"},
    "abort": {"focus": {"not focused"}, "track": {"stopped"}, "survey": "STOPPED"},
    "dead link": {"focus": {"error"}, "track": {"error"}, "survey": "FAILED"},
    "bleaching": {"focus": {"bleached"}, "track": {"bleached"},
                  "survey": {"bleached", "not found"}},
    "emitter lost": {"focus": {"bleached", "lost"}, "track": {"bleached", "lost"},
                     "survey": {"bleached", "not found", "not focused"}},
}
REASON = {"dropped reply": "", "delayed reply": "", "garbled reply": "",
          "latched GCS error": "", "servo off": "servo is off", "counter overflow": "overflow",
          "over-rate": "above the safe maximum", "disconnect": "hardware fault",
          "dead link": "after one recovery attempt", "abort": "stopped",
          "counter disconnect": "counter count",
          "bleaching": "background", "emitter lost": ""}


def _current_emitter(m) -> int:
    """Index of the emitter nearest the focus now (the one being focused / tracked)."""
    focus = m.focus_position_um()
    d = [np.linalg.norm(m.sample.emitter_position_um(i, m.clock.now()) - focus)
         for i in range(len(m.sample.emitters))]
    return int(np.argmin(d))


# -- running a cell -------------------------------------------------------------------------------
def run(kind: str, tmp_path: Path, arm=None):
    proc = make_procedure(kind, tmp_path)
    proc.arm = arm
    if isinstance(arm, _RowRecorder):
        proc.row_hook = arm.wrap

    error = None
    try:
        path = run_headless(proc, tmp_path / f"{kind}.csv", progress=False, timeout_s=60)
    except HeadlessRunError as exc:
        error, path = exc, exc.path
    return proc, path, error


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    """Fault-free run of each procedure: its command counts (to place the faults) and rows."""
    out = {}
    for kind in ("focus", "track", "survey"):
        seen: dict = {}
        proc, path, error = run(kind, tmp_path_factory.mktemp(kind), _RowRecorder(seen))
        assert error is None, error
        m = proc.closed_hardware.microscope
        out[kind] = (len(m.stage_emulator.log), len(m.counter_emulator.log), path)
        out[kind + " rows"] = seen.get("rows", [])
    return out


class _RowRecorder:
    """An ``arm`` hook that records into ``seen["rows"]`` the command counts (stage, counter)
    at each row the procedure emits (where a survey's emitters begin and end)."""

    def __init__(self, seen: dict) -> None:
        self.seen, self.hw = seen, None

    def __call__(self, hw) -> None:
        self.hw = hw

    def wrap(self, proc) -> None:
        emit = proc.emit  # the worker's

        def counting(topic, record, *args, **kwargs):
            if topic == "results" and self.hw is not None:
                m = self.hw.microscope
                self.seen.setdefault("rows", []).append((len(m.stage_emulator.log),
                                                         len(m.counter_emulator.log)))
            return emit(topic, record, *args, **kwargs)

        proc.emit = counting


def read_csv(path: Path, columns: list[str]) -> pd.DataFrame:
    """Load the CSV, checking it is complete: ends with a newline, every data line has every
    field, and PyMeasure's own reader accepts it."""
    text = path.read_text(encoding="utf-8")
    assert text.endswith("\n"), "truncated last line"
    data_lines = [ln for ln in text.splitlines() if not ln.startswith("#")]
    header = data_lines[0].split(",")
    assert header == columns
    for ln in data_lines[1:]:
        assert len(ln.split(",")) == len(header), f"incomplete row {ln!r}"
    frame = pd.read_csv(io.StringIO("\n".join(data_lines) + "\n"))
    assert len(frame) == len(data_lines) - 1
    return frame


def check_stage(proc, kind: str, link_alive: bool = True, rows=None) -> None:
    """The stage ended inside travel and box, is not moving, no MOV ever left the box, no
    AutoZero was ever sent, and (link alive) the last motion command was a halt."""
    m = proc.closed_hardware.microscope
    emulator = m.stage_emulator
    mnemonics = [c.split(b" ")[0].strip().upper() for c in emulator.log]
    assert b"ATZ" not in mnemonics
    idx = [m.axis_map[a] for a in "xyz"]
    names = list(emulator.axis_names)
    if link_alive:  # halted last, or (after a failure) gone back to where the run started
        motion = [c for c in mnemonics if c in (b"MOV", b"MVR", b"HLT", b"STP", b"\x18")]
        final_target = emulator.target_um()[[names.index(a) for a in idx]]
        assert motion[-1] == b"HLT" or np.allclose(final_target, m.scenario.start_um,
                                                   atol=1e-6)
    targets = [np.array([t[a] if a in t else np.nan for a in idx]) for _, t in
               emulator.moves_log]
    assert targets, "no move at all"
    if kind == "survey":
        coarse = make_scenario("field", 0).coarse_positions_um[:N_SURVEY]
        # each emitter's box is around its corrected start (listed + drift + list offset, as
        # its row records): allow the largest correction recorded
        shift = np.zeros(3)
        if rows is not None and len(rows):
            corr = (rows[list(C.DRIFT_COLUMNS)].to_numpy(float)
                    + rows[list(C.LIST_OFFSET_COLUMNS)].to_numpy(float))
            shift = np.nanmax(np.abs(corr), axis=0) + 1e-6
        lo = np.maximum(coarse.min(axis=0) - SURVEY_BOX_UM - shift, TRAVEL[0])
        hi = np.minimum(coarse.max(axis=0) + SURVEY_BOX_UM + shift, TRAVEL[1])
        start = np.asarray(proc.opened_hardware.microscope.scenario.start_um)
        # transit steps are capped too; after a halt the controller's target is where the
        # stage stopped (somewhere along its last move), and the next capped step is measured
        # from there: the log does not hold that point, so the first move after a halt is
        # only checked against the cap plus the last step
        after_halt, n_mov = set(), 0
        for c in mnemonics:
            if c == b"MOV":
                n_mov += 1
            elif c in (b"HLT", b"STP", b"\x18"):
                after_halt.add(n_mov)
        previous, last_step = start, 0.0
        for k, p in enumerate(targets):
            step = float(np.linalg.norm(p - previous))
            slack = last_step if k in after_halt else 1e-6  # MOV: 10 digits
            assert step <= TRANSIT_STEP_UM + slack
            previous, last_step = p, step
        lo, hi = np.minimum(lo, start), np.maximum(hi, start)
    else:
        start = np.asarray(m.scenario.start_um)
        half = FOCUS_BOX_UM if kind == "focus" else TRACK_BOX_UM
        lo, hi = start - half, start + half
    allowed = np.vstack(targets)
    assert np.all(allowed >= lo - 1e-6) and np.all(allowed <= hi + 1e-6), "MOV outside the box"
    # halted: after the last command, let the piezo settle (the emulator keeps its physics);
    # nothing is moving and the position is inside the box
    m.clock.advance(0.05)
    assert emulator.moving_mask() == 0
    true = emulator.true_position_um()[[names.index(a) for a in idx]]
    assert np.all(true >= lo - 0.02) and np.all(true <= hi + 0.02)


CELLS = [(fault, kind) for fault in FAULTS for kind in ("focus", "track", "survey")]


@pytest.mark.parametrize(("fault", "kind"), CELLS, ids=[f"{k}-{f.replace(' ', '_')}"
                                                        for f, k in CELLS])
def test_fault_matrix(fault, kind, tmp_path, baseline):
    n_stage, n_counter, _ = baseline[kind]
    k_stage, k_counter = int(0.3 * n_stage), int(0.3 * n_counter)
    if kind == "survey":  # inside the second emitter's focus: early in its span of commands
        (s0, c0), (s1, c1) = baseline["survey rows"][:2]
        k_stage, k_counter = s0 + int(0.25 * (s1 - s0)), c0 + int(0.25 * (c1 - c0))
    arm_fault = FAULTS[fault]
    proc, path, error = run(kind, tmp_path, lambda hw: arm_fault(hw, k_stage, k_counter))
    expected = EXPECTED[fault][kind]
    columns = type(proc).DATA_COLUMNS
    frame = read_csv(path, columns)

    if expected == "STOPPED":  # the emitter in progress has no row; a resume redoes it
        assert error is None and 1 <= len(frame) < N_SURVEY
        assert set(frame[C.OUTCOME]) == {"focused"}
    elif expected == "FAILED":
        assert error is not None and error.status == Procedure.FAILED
        assert len(frame) < N_SURVEY  # the emitter in progress has no row
        assert (frame[C.OUTCOME] != "error").all()
    else:
        assert error is None, f"{fault}/{kind}: {error}"
        if kind == "survey":
            assert len(frame) == N_SURVEY and frame[C.NAME].is_unique
            later = frame.iloc[1:]  # the fault is armed inside the second emitter
            outcomes = set(later[C.OUTCOME])
            assert outcomes & expected, (fault, frame[[C.OUTCOME, C.REASON]])
            if expected is SURVIVED["survey"]:
                assert set(frame[C.OUTCOME]) == {"focused"}
            elif REASON[fault]:
                hit = later[later[C.OUTCOME] != "focused"]
                assert hit[C.REASON].str.contains(REASON[fault]).any(), hit[C.REASON].tolist()
        else:
            final = frame.iloc[-1]
            assert final[C.STATUS] in expected, (fault, kind, final[C.STATUS],
                                                 final.get(C.REASON))
            if kind == "focus" and REASON[fault]:
                assert REASON[fault] in final[C.REASON], final[C.REASON]
            if kind == "focus" and fault in ("counter overflow", "over-rate"):
                # went back to the last safe position: the start or the first in-zone centre
                rows = frame.iloc[:-1]
                safe = [rows.iloc[0]] + [r for _, r in rows.iterrows() if r[C.IN_ZONE] == 1.0]
                here = final[[C.X, C.Y, C.Z]].to_numpy(float)
                assert min(np.abs(r[[C.X, C.Y, C.Z]].to_numpy(float) - here).max()
                           for r in safe[:2]) < 1e-6
            if kind == "focus" and fault in ("bleaching", "emitter lost"):
                # stopped soon after the fault, did not wander on to the end of the budget
                # (FOCUS_ITERATIONS of the paper's iterations: 7 measurements each)
                assert frame.iloc[-2][C.MEASUREMENTS] < 7 * FOCUS_ITERATIONS
    if expected is SURVIVED[kind]:  # the recovery really happened, and only once per fault
        stage, counter = proc.closed_hardware.stage, proc.closed_hardware.counter
        if fault != "latched GCS error":
            assert counter.recovered >= 1 and counter.broken is None, counter.events
        assert stage.recovered >= 1 and stage.broken is None, stage.events
    check_stage(proc, kind, link_alive=fault != "disconnect", rows=frame)
    assert proc.max_poll_gap_s() < MAX_POLL_GAP_S


def test_baseline_runs_are_clean(baseline):
    for kind in ("focus", "track", "survey"):
        path = baseline[kind][2]
        proc_cls = {"focus": FocusProcedure, "track": TrackProcedure,
                    "survey": SurveyProcedure}[kind]
        frame = read_csv(path, proc_cls.DATA_COLUMNS)
        results = Results.load(str(path), procedure_class=proc_cls)
        assert len(results.data) == len(frame)
        if kind == "survey":
            assert set(frame[C.OUTCOME]) == {"focused"}
        else:
            assert frame.iloc[-1][C.STATUS] == SURVIVED[kind].copy().pop()


# -- transport: TCP reconnect, server hand-over ----------------------------------------------
def test_tcp_links_are_reopened_once_and_the_focus_completes(tmp_path):
    """A network glitch (the server drops the connection) on the stage and on the counter link
    mid-run: each is re-opened once (socket://), ERR? / SS read, the call repeated; the run
    focuses and no move left the box."""
    from find_plugin.sim.microscope import SimulatedMicroscope
    from find_plugin.sim.server import serve_microscope

    m = SimulatedMicroscope("default", seed=3)
    stage_server, counter_server = serve_microscope(m, 0, 0)
    try:
        at_command(m.stage_emulator, 200, stage_server.drop_client)
        at_command(m.counter_emulator, 150, counter_server.drop_client)
        proc = HookedFocus(stage_address=stage_server.url, counter_address=counter_server.url,
                           max_iterations=FOCUS_ITERATIONS, stop_when_focused=False,
                           box_half_size=FOCUS_BOX_UM, dwell=2e-3)
        path = run_headless(proc, tmp_path / "tcp.csv", progress=False, timeout_s=60)
    finally:
        stage_server.close()
        counter_server.close()
    frame = read_csv(path, FocusProcedure.DATA_COLUMNS)
    assert frame.iloc[-1][C.STATUS] == "focused"
    hw = proc.closed_hardware
    assert hw.stage.link.reconnects == 1 and hw.stage.recovered == 1, hw.stage.events
    assert hw.counter.link.reconnects == 1 and hw.counter.recovered == 1, hw.counter.events
    assert stage_server.clients_served == 2 and counter_server.clients_served == 2
    start = np.asarray(m.scenario.start_um)
    for _, targets in m.stage_emulator.moves_log:
        for k, axis in enumerate("123"):
            assert abs(targets[axis] - start[k]) <= FOCUS_BOX_UM + 1e-6
    assert proc.max_poll_gap_s() < MAX_POLL_GAP_S


def test_a_client_reconnecting_at_once_gets_its_own_first_reply():
    """Server fix: the previous client's transmit thread must be gone before a new client is
    served, or it may take (and lose) the new client's first reply."""
    import socket

    from find_plugin.sim.clock import SimClock
    from find_plugin.sim.e727 import E727Emulator
    from find_plugin.sim.server import EmulatorServer

    emulator = E727Emulator(SimClock())
    with EmulatorServer(emulator) as server:
        for _ in range(15):
            old = socket.create_connection(("127.0.0.1", server.port), timeout=1.0)
            old.sendall(b"CSV?\n")
            assert old.recv(100) == b"2.0\n"
            old.close()
            new = socket.create_connection(("127.0.0.1", server.port), timeout=1.0)
            try:
                new.sendall(b"SAI?\n")
                data = b""
                while not data.endswith(b"3\n"):
                    chunk = new.recv(100)
                    assert chunk, f"connection closed, got {data!r}"
                    data += chunk
                assert data == b"1 \n2 \n3\n"
            finally:
                new.close()
        assert server.clients_refused == 0


# -- data safety --------------------------------------------------------------------------------
class _RowProbe(Procedure):
    """Emits rows and reads its own CSV back after each one (from the Worker thread)."""

    DATA_COLUMNS = ["Index", "Value"]

    def execute(self):
        self.last_lines = []
        for i in range(5):
            self.emit("results", {"Index": i, "Value": 0.5 * i})
            text = Path(self.output_path).read_text(encoding="utf-8")
            self.last_lines.append(text.splitlines()[-1])


def test_rows_are_on_disk_as_soon_as_they_are_emitted(tmp_path):
    """PyMeasure's Worker writes each row synchronously (FileHandler, flushed per line)."""
    probe = _RowProbe()
    run_headless(probe, tmp_path / "probe.csv", progress=False)
    assert probe.last_lines == [f"{i},{0.5 * i}" for i in range(5)]


def test_sigkill_mid_track_leaves_a_complete_csv(tmp_path):
    """A crash (SIGKILL) mid-run: every line in the CSV is complete and it loads."""
    import os
    import signal
    import subprocess
    import sys

    out = tmp_path / "track.csv"
    code = ("import sys;from find_plugin.procedures.headless import run_headless;"
            "from find_plugin.procedures.track import TrackProcedure;"
            "run_headless(TrackProcedure(seed=1, duration=1e6), sys.argv[1], progress=False)")
    child = subprocess.Popen([sys.executable, "-c", code, str(out)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and child.poll() is None:
            if out.exists() and out.read_text(encoding="utf-8").count("\n") > 80:
                break
            time.sleep(0.01)
        child.send_signal(signal.SIGKILL)
    finally:
        child.wait(10)
    frame = read_csv(out, TrackProcedure.DATA_COLUMNS)
    assert len(frame) > 20 and not frame[[C.X, C.Y, C.Z, C.STATUS]].isna().any().any()
