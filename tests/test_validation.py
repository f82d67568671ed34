"""Bad input: every procedure parameter is validated with a message naming it
and its allowed range, before any hardware is opened; malformed emitter lists and bad addresses
give one clear error; the command line prints it and exits 2 without a traceback."""

from __future__ import annotations

import argparse
import math
import subprocess
import sys

import numpy as np
import pytest

from find_plugin.cli.commands import (
    add_focus_arguments,
    add_track_arguments,
    run_focus_cli,
    run_track_cli,
)
from find_plugin.cli.survey_command import add_survey_arguments, run_survey_cli
from find_plugin.hardware import HardwareError
from find_plugin.loops.emitter_listing import read_emitter_list
from find_plugin.loops.emitters import EmitterListError
from find_plugin.procedures.focus import FocusProcedure
from find_plugin.procedures.headless import run_headless
from find_plugin.procedures.survey import SurveyProcedure
from find_plugin.procedures.track import TrackProcedure
from find_plugin.procedures.validation import ParameterError


@pytest.mark.parametrize(("cls", "name", "value", "words"), [
    (FocusProcedure, "dwell", -1.0, "Dwell (dwell) = -1.0: must be a finite number in "
                                    "[1e-05, 1] s"),
    (FocusProcedure, "dwell", math.nan, "Dwell (dwell) = nan"),
    (FocusProcedure, "peak_rate", math.inf, "I_max (peak_rate) = inf"),
    (FocusProcedure, "eps", 0.95, "Epsilon (eps) = 0.95: must be a finite number in [0.001, 0.9]"),
    (FocusProcedure, "eps", "ten", "Epsilon (eps) = 'ten'"),
    (FocusProcedure, "sigma_z", "0.4 nm", "units 'nm' do not match"),
    (FocusProcedure, "max_iterations", 2.5, "Max iterations (max_iterations) = 2.5: must be an "
                                            "integer in [1, 100000]"),
    (FocusProcedure, "max_iterations", 0, "[1, 100000]"),
    (FocusProcedure, "seed", -3, "Seed (seed) = -3: must be an integer in [0, 2147483647]"),
    (FocusProcedure, "stop_when_focused", "maybe", "must be true or false"),
    (FocusProcedure, "scenario", "moon", "must be one of default, dim, blinking"),
    (FocusProcedure, "emitter_name", "NV,1", "Emitter name (emitter_name)"),
    (FocusProcedure, "emitter_name", "NV\n1", "control characters"),
    (FocusProcedure, "start_y", math.nan, "Start y (start_y) = nan"),
    (FocusProcedure, "transit_step", 0.0, "Transit step (transit_step) = 0.0: must be a finite "
                                          "number in [0.01, 100] um"),
    (FocusProcedure, "sigma_x", None, "it is not set"),
    (TrackProcedure, "duration", -5.0, "Duration (duration) = -5.0"),
    (TrackProcedure, "lost_threshold", 1.0, "Lost threshold (lost_threshold)"),
    (TrackProcedure, "decimate", 1.5, "Row decimation (decimate)"),
    (SurveyProcedure, "trace_periods", -1, "Trace periods (trace_periods)"),
    (SurveyProcedure, "max_step", 1e9, "Max step (max_step)"),
])
def test_a_bad_parameter_is_named_with_its_allowed_range(cls, name, value, words):
    procedure = cls(**{name: value})
    with pytest.raises(ParameterError) as info:
        procedure.validate()
    assert words in str(info.value)
    assert info.value.parameter == name and isinstance(info.value, ValueError)


def test_good_parameters_are_converted_and_stored_back():
    procedure = FocusProcedure(dwell="0.004 s", max_iterations=12.0, stop_when_focused="false")
    procedure.validate()
    assert procedure.dwell == 0.004 and procedure.max_iterations == 12
    assert isinstance(procedure.max_iterations, int) and procedure.stop_when_focused is False
    for cls in (FocusProcedure, TrackProcedure, SurveyProcedure):
        cls().validate()  # the defaults are valid


@pytest.mark.parametrize(("kw", "error", "words"), [
    ({"stage_address": "not an address"}, HardwareError, "Stage address (stage_address)"),
    ({"counter_address": ""}, HardwareError, "Counter address (counter_address)"),
    ({"stage_address": "socket://127.0.0.1:1"}, HardwareError, "must both be 'simulated'"),
    ({"stage_address": "socket://127.0.0.1:50000", "counter_address": "socket://127.0.0.1:50000"},
     HardwareError, "Stage address (stage_address) and Counter address (counter_address) are "
                    "the same address 'socket://127.0.0.1:50000'"),
    ({"snr": 0.0, "peak_rate": 1.0, "background": 0.0, "dwell": 1e-5}, None, None),
])
def test_addresses_and_combinations(kw, error, words):
    procedure = FocusProcedure(**kw)
    if error is None:
        procedure.validate()
        return
    with pytest.raises(error) as info:
        procedure.validate()
    assert words in str(info.value)


def test_scripts_get_the_same_address_check():
    """open_hardware (what scripts call) checks the pair as the CLI and the Procedures do,
    before anything is opened."""
    from find_plugin.hardware import check_addresses, open_hardware

    with pytest.raises(HardwareError, match="the same address 'socket://127.0.0.1:1'"):
        open_hardware("socket://127.0.0.1:1", " SOCKET://127.0.0.1:1 ")
    with pytest.raises(HardwareError, match="must both be 'simulated'"):
        open_hardware("simulated", "socket://127.0.0.1:1")
    assert check_addresses(" simulated", "Simulated ") == ("simulated", "simulated")
    assert check_addresses("socket://h:50000", "socket://h:50001") == (
        "socket://h:50000", "socket://h:50001")


def test_survey_files_are_checked(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("name,x_um,y_um,z_um\nA,1,2,3\nB,1,2,nan\n", encoding="utf-8")
    with pytest.raises(EmitterListError, match="line 3, field 'z_um': not finite"):
        SurveyProcedure(emitter_file=str(bad)).validate()
    with pytest.raises(ParameterError, match=r"Resume from \(resume_from\).*no such file"):
        SurveyProcedure(resume_from=str(tmp_path / "gone.csv")).validate()
    other = tmp_path / "other.csv"
    other.write_text("a,b\n1,2\n", encoding="utf-8")
    with pytest.raises(ParameterError, match="not a survey CSV"):
        SurveyProcedure(resume_from=str(other)).validate()
    with pytest.raises(ParameterError, match="required on real hardware"):
        SurveyProcedure(stage_address="socket://127.0.0.1:1",
                        counter_address="socket://127.0.0.1:2").validate()


def test_startup_validates_before_opening_anything(tmp_path):
    procedure = FocusProcedure(dwell=math.nan)
    with pytest.raises(ParameterError, match="Dwell"):
        run_headless(procedure, tmp_path, progress=False)
    assert procedure.closed_hardware is None and not list(tmp_path.iterdir())


def test_a_start_outside_the_travel_is_refused_before_any_motion_and_any_file(tmp_path):
    procedure = FocusProcedure(go_to_start=True, start_x=150.0)
    with pytest.raises(ParameterError, match=r"Start x .* inside the stage travel \[0, 100\]"):
        run_headless(procedure, tmp_path, progress=False)
    emulator = procedure.closed_hardware.microscope.stage_emulator
    assert not emulator.moves_log
    assert not any(c.startswith((b"MOV ", b"MVR ")) for c in emulator.log)
    assert not list(tmp_path.iterdir())


def test_a_survey_list_outside_the_travel_is_refused_before_any_motion_and_any_file(tmp_path):
    listed = tmp_path / "far.csv"
    listed.write_text("name,x_um,y_um,z_um\nA,50,50,50\nB,50,50,101\n", encoding="utf-8")
    procedure = SurveyProcedure(emitter_file=str(listed))
    with pytest.raises(EmitterListError, match="line 3, field 'z_um': 101 µm outside the travel"):
        run_headless(procedure, tmp_path / "out", progress=False)
    emulator = procedure.closed_hardware.microscope.stage_emulator
    assert not emulator.moves_log
    assert not any(c.startswith((b"MOV ", b"MVR ")) for c in emulator.log)
    assert not (tmp_path / "out").exists()


def _cli(add, run, argv, capsys):
    args = add(argparse.ArgumentParser()).parse_args(argv)
    code = run(args)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize(("command", "argv", "words"), [
    ("focus", ["--dwell", "nan"], "error: --dwell = nan"),
    ("focus", ["--max-iterations", "0"], "--max-iterations = 0: must be an integer in [1, "),
    ("focus", ["--stage", "bogus"], "error: --stage 'bogus'"),
    ("focus", ["--stage", "socket://127.0.0.1:1"], "--stage and --counter must both be"),
    ("track", ["--duration", "-1"], "--duration = -1.0"),
    ("survey", ["--eps", "1.5"], "--eps = 1.5"),
    ("focus", ["--box", "500"], "--box = 500.0: must be a finite number in [0.01, 100] um"),
    ("focus", ["--peak-rate", "0"], "--peak-rate = 0.0"),
    ("focus", ["--seed", "-1"], "--seed = -1: must be an integer in [0, 2147483647]"),
    ("focus", ["--sigma", "0.1,0.1,20"], "--sigma (z) = 20.0: must be a finite number in"),
])
def test_cli_prints_one_error_and_exits_2(tmp_path, capsys, command, argv, words):
    add, run = {"focus": (add_focus_arguments, run_focus_cli),
                "track": (add_track_arguments, run_track_cli),
                "survey": (add_survey_arguments, run_survey_cli)}[command]
    code, out, err = _cli(add, run, ["--output", str(tmp_path) + "/", "--quiet", *argv], capsys)
    assert code == 2 and words in err and err.count("\n") == 1 and out == ""
    assert not list(tmp_path.iterdir())  # nothing was written, nothing opened


@pytest.mark.parametrize(("content", "words"), [
    (b"name,x_um,y_um\nA,1,2\n", "line 1, field 'z_um or z': missing column"),
    (b"name,x_um,y_um,z_um\nA,1,two,3\n", "line 2, field 'y_um': not a number: 'two'"),
    (b"name,x_um,y_um,z_um\nA,1,2,inf\n", "line 2, field 'z_um': not finite"),
    (b"name,x_um,y_um,z_um\nA,1,2,3\nA,1,2,3\n", "line 3, field 'name': duplicate name"),
    (b"name,x_um,y_um,z_um\nA,1,2,300\n", "outside the travel [0, 100]"),
    (b"", "field 'header': empty file"),
    ("name,x_um,y_um,z_um\nA,1,2,3\n".encode("utf-16"), "not UTF-8 text"),
    (bytes(range(256)) * 4, "file"),
])
def test_cli_refuses_a_malformed_emitter_list(tmp_path, capsys, content, words):
    listed = tmp_path / "list.csv"
    listed.write_bytes(content)
    out_dir = tmp_path / "out"
    code, out, err = _cli(add_survey_arguments, run_survey_cli,
                          ["--emitters", str(listed), "--output", str(out_dir) + "/",
                           "--quiet"], capsys)
    assert code == 2 and words in err and str(listed) in err and err.count("\n") == 1
    assert not out_dir.exists()


def test_emitter_list_reader_edge_cases(tmp_path):
    path = tmp_path / "cr.csv"
    path.write_bytes(b"name,x,y,z\rA,1,2,3\rB,4,5,6\r")  # classic-Mac line ends
    assert [t.name for t in read_emitter_list(path)] == ["A", "B"]
    for body, words in [("x,name,y,z\n1,#A,2,3\n", "starts with '#'"),
                        ('name,x,y,z\n"A""B",1,2,3\n', "double quote"),
                        ("name,x,y,z\nA\x07,1,2,3\n", "control character"),
                        ("name,x,y,z\nA,1_0,2,3\n", "not a number: '1_0'"),
                        ("name,x,y,z\n" + "N" * 200_000 + ",1,2,3\n", "not a readable CSV"),
                        ("name,x,y,z\n" + "N" * 101 + ",1,2,3\n", "longer than 100")]:
        path.write_text(body, encoding="utf-8")
        with pytest.raises(EmitterListError, match=words):
            read_emitter_list(path)
    with pytest.raises(EmitterListError, match="cannot be read"):
        read_emitter_list(tmp_path)  # a directory


def test_cli_has_no_traceback_for_bad_input():
    result = subprocess.run([sys.executable, "-m", "find_plugin.cli", "focus", "--dwell", "-2",
                             "--quiet"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr and "--dwell = -2.0" in result.stderr


def test_validation_accepts_numpy_values():
    procedure = FocusProcedure(dwell=np.float64(0.003), max_iterations=np.int64(7))
    procedure.validate()
    assert procedure.max_iterations == 7
