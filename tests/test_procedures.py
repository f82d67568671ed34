"""The PyMeasure procedures headless through a Worker on the simulator (real drivers and
emulators in-process): CSV columns and values against the simulated truth, abort, survey resume
after SIGKILL."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pymeasure.experiment import Procedure, Results

from find_plugin.cli.commands import (
    add_focus_arguments,
    run_focus_cli,
)
from find_plugin.cli.survey_command import add_survey_arguments, run_survey_cli
from find_plugin.core import PAPER_SIGMA_UM, TargetZone
from find_plugin.loops import columns as C
from find_plugin.loops.options import SurveyOptions
from find_plugin.loops.survey import read_survey_rows
from find_plugin.procedures.focus import FocusProcedure
from find_plugin.procedures.headless import HeadlessRunError, run_headless
from find_plugin.procedures.track import TrackProcedure
from find_plugin.sim.scenarios import make_scenario

SIGMA = np.array(PAPER_SIGMA_UM)


def load(path: Path):
    return Results.load(str(path)).data


def test_focus_procedure_headless_csv_matches_the_truth(tmp_path):
    proc = FocusProcedure(seed=5)
    path = run_headless(proc, tmp_path, progress=False)
    assert proc.status == Procedure.FINISHED and path.parent == tmp_path
    data = load(path)
    assert list(data.columns) == FocusProcedure.DATA_COLUMNS
    final = data.iloc[-1]
    assert final[C.STATUS] == "focused"
    # t_focus in measurements and s (needs loops/focus.py to fill the FocusOutcome fields)
    assert 0 < final[C.T_FOCUS_MEASUREMENTS] <= final[C.MEASUREMENTS]
    assert 0 < final[C.T_FOCUS_S] <= final[C.ELAPSED]
    truth = make_scenario("default", 5)
    emitter = truth.emitters[0].position_um
    offset = (np.array([final[C.X], final[C.Y], final[C.Z]]) - emitter) / SIGMA
    assert TargetZone(0.1).contains(offset)
    np.testing.assert_allclose(data.iloc[0][[C.X, C.Y, C.Z]].astype(float), truth.start_um,
                               atol=1e-6)
    rows = data.iloc[:-1]
    # normalised with the calibration the run used (on the simulator: the scenario's own)
    meta = dict(line.strip("#\t").split(": ", 1) for line in path.read_text().splitlines()
                if line.startswith("#\t") and ": " in line)
    i_max, background = float(meta["I_max used (cps)"]), float(meta["Background used (cps)"])
    np.testing.assert_allclose(rows[C.INTENSITY], (rows[C.RATE] - background) / i_max,
                               rtol=1e-5, atol=1e-6)
    assert np.all(np.abs(rows[[C.X, C.Y, C.Z]].to_numpy(float) - truth.start_um) <= 2.0)
    header = path.read_text().split("#Data:")[0]
    # the delta the default method used: the sample radius where one sample carries the most
    # position information for these counts (Poisson, 1.1 kcps background: 1.404 sigma)
    assert "Delta used: 1.404" in header and "simulated scenario default seed 5" in header
    # never reuse a file name: a second run into the same file path gets a new name
    again = run_headless(FocusProcedure(seed=5), path, progress=False)
    assert again != path and again.exists()


def test_focus_cli_prints_csv_and_final_position(tmp_path, capsys):
    args = add_focus_arguments(argparse.ArgumentParser()).parse_args(
        ["--output", str(tmp_path / "f.csv"), "--seed", "3", "--quiet"])
    assert run_focus_cli(args) == 0
    out = capsys.readouterr().out
    assert f"wrote {tmp_path / 'f.csv'}" in out and "focus ended focused" in out
    import re

    pos = [float(v) for v in re.search(r"x=(\S+) y=(\S+) z=(\S+) µm", out).groups()]
    assert np.all(np.abs(np.array(pos) - 50.0) / SIGMA <= 0.45)  # near the emitter (50, 50, 50)


def test_bad_parameter_fails_before_motion_and_before_any_file(tmp_path):
    from find_plugin.hardware import HardwareError

    proc = FocusProcedure(stage_address="not an address", counter_address="simulated")
    with pytest.raises(HardwareError, match="Stage address"):
        run_headless(proc, tmp_path, progress=False)
    assert proc.closed_hardware is None and not list(tmp_path.iterdir())


def test_track_procedure_follows_the_drift(tmp_path):
    proc = TrackProcedure(seed=2, duration=20.0, dwell=3e-3, snr=24.4)
    path = run_headless(proc, tmp_path, progress=False)
    data = load(path)
    assert list(data.columns) == TrackProcedure.DATA_COLUMNS
    assert data.iloc[-1][C.STATUS] == "finished" and data.iloc[-1][C.ELAPSED] >= 20.0
    rows = data.iloc[20:-1]
    assert rows[C.INTENSITY].mean() >= 0.9
    sample = proc.closed_hardware.microscope.sample
    truth = np.array([sample.emitter_position_um(0, t0 + t) for t0, t in
                      zip([0.0] * len(rows), rows[C.ELAPSED], strict=True)])
    # elapsed is measured from the track start, a few ms after t = 0 of the simulator
    err = rows[[C.X, C.Y, C.Z]].to_numpy(float) - truth
    assert np.all(np.sqrt((err**2).mean(axis=0)) <= [0.02, 0.02, 0.06])


def test_abort_mid_run_leaves_the_stage_halted_and_the_csv_valid(tmp_path):
    proc = TrackProcedure(seed=1, duration=1e6, realtime=False)
    with pytest.raises(HeadlessRunError) as info:
        run_headless(proc, tmp_path, progress=False, stop_after_s=1.0)
    assert info.value.status == Procedure.ABORTED
    text = info.value.path.read_text()
    assert text.endswith("\n")
    data = load(info.value.path)
    assert len(data) > 10 and not data.isna().all(axis=1).any()
    assert data.iloc[-1][C.STATUS] == "stopped"
    emulator = proc.closed_hardware.microscope.stage_emulator
    motion = [c for c in emulator.log if c.split(b" ")[0].strip() in (b"MOV", b"HLT")]
    assert motion[-1].startswith(b"HLT")
    start = make_scenario("drift", 1).start_um
    for _, targets in emulator.moves_log:  # nothing ever left the 10 µm box
        for k, axis in enumerate("123"):
            if axis in targets:
                assert abs(targets[axis] - start[k]) <= 10.0 + 1e-9


def _count_rows(path: Path) -> int:
    if not path.exists():
        return 0
    return sum(1 for ln in path.read_text().splitlines()[1:] if ln and not ln.startswith("#"))


def test_survey_100_emitters_killed_and_resumed(tmp_path):
    """Acceptance: 100 simulated emitters (SNR 5-50, I_max 25-250 kcps): >= 90 %
    focused within 26 iterations, one row per emitter; a SIGKILL halfway and a rerun on the
    same output complete the rest without duplicating rows."""
    out = tmp_path / "survey.csv"
    code = ("import argparse,sys;from find_plugin.cli.survey_command import *;"
            "p=add_survey_arguments(argparse.ArgumentParser());"
            "sys.exit(run_survey_cli(p.parse_args(sys.argv[1:])))")
    child = subprocess.Popen([sys.executable, "-c", code, "--output", str(out), "--quiet",
                              "--scenario", "paper-field", "--method", "paper", "--snr", "10"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.monotonic() + 120
        while _count_rows(out) < 50 and time.monotonic() < deadline and child.poll() is None:
            time.sleep(0.02)
        child.send_signal(signal.SIGKILL)
    finally:
        child.wait(10)
    first = read_survey_rows(out)
    assert 40 <= len(first) < 100

    args = add_survey_arguments(argparse.ArgumentParser()).parse_args(
        ["--output", str(out), "--quiet", "--scenario", "paper-field", "--method", "paper",
         "--snr", "10"])
    assert run_survey_cli(args) == 0
    resumed = tmp_path / "survey_1.csv"
    rows = read_survey_rows(resumed)
    names = [r[C.NAME] for r in rows]
    assert len(names) == 100 and len(set(names)) == 100
    old = {r[C.NAME]: r for r in first}
    for r in rows:  # the rows done before the kill are carried over unchanged
        if r[C.NAME] in old:
            assert r[C.T_FOCUS_MEASUREMENTS] == old[r[C.NAME]][C.T_FOCUS_MEASUREMENTS]
    t_focus = np.array([r[C.T_FOCUS_MEASUREMENTS] for r in rows])
    focused = np.array([r[C.OUTCOME] == "focused" for r in rows])
    # 26 of FiND-6's iterations: the first centre measurement, then 7 measurements each
    assert np.mean(focused & (t_focus >= 0) & (t_focus <= 1 + 26 * 7)) >= 0.90
    truth = make_scenario("paper-field", 0)
    by_name = {e.name: e for e in truth.emitters}
    inside = [TargetZone(0.1).contains(
        (np.array([r[C.FINAL_X], r[C.FINAL_Y], r[C.FINAL_Z]]) - by_name[r[C.NAME]].position_um)
        / by_name[r[C.NAME]].sigma_um) for r in rows]
    assert np.mean(inside) >= 0.90
    i_true = np.array([by_name[r[C.NAME]].peak_rate_cps for r in rows])
    i_meas = np.array([r[C.I_MAX] for r in rows])
    assert np.median(np.abs(i_meas / i_true - 1)) < 0.1


def test_a_failing_emitter_never_stops_the_survey():
    from find_plugin.hardware import open_hardware
    from find_plugin.loops.emitters import EmitterTarget
    from find_plugin.loops.survey import survey

    hw = open_hardware(scenario="field", seed=0)
    try:
        good = [EmitterTarget(e.name, tuple(p)) for e, p in
                zip(hw.microscope.scenario.emitters[:2],
                    hw.microscope.scenario.coarse_positions_um[:2], strict=True)]
        edge = EmitterTarget("EDGE", (99.95, 50.0, 50.0))  # samples would leave the travel
        from find_plugin.core import Calibration

        cal = Calibration(peak_rate_cps=200e3, background_cps=1100.0, dwell_s=10e-3)
        # search=False: FiND itself starts at EDGE (a search would find nothing there and
        # record "not found" without moving out of the travel)
        result = survey(hw.stage, hw.counter, cal, [good[0], edge, good[1]], options=SurveyOptions(
            done_names={"nobody"}, trace_periods=20, clock=hw.clock, search=False))
    finally:
        hw.close()
    outcomes = {r[C.NAME]: (r[C.OUTCOME], r[C.REASON]) for r in result.rows}
    assert outcomes[good[0].name][0] == "focused" and outcomes[good[1].name][0] == "focused"
    assert outcomes["EDGE"][0] in ("not focused", "not found", "error")
    assert outcomes["EDGE"][1] != "-"
    assert "," not in outcomes["EDGE"][1]
