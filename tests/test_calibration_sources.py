"""On the simulator the command line and the Procedures take the scenario's own calibration
for every value the user does not give; real hardware keeps the defaults."""

from __future__ import annotations

import argparse
import io
import logging
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from find_plugin.cli.commands import add_focus_arguments, run_focus_cli
from find_plugin.loops import columns as C
from find_plugin.procedures.base import HARDWARE_DEFAULTS
from find_plugin.procedures.focus import FocusProcedure
from find_plugin.procedures.survey import SurveyProcedure
from find_plugin.procedures.track import TrackProcedure
from find_plugin.sim.scenarios import make_scenario, scenario_calibration


def _metadata(path) -> dict[str, str]:
    meta = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("#\t") and ": " in line:
            key, _, value = line[2:].partition(": ")
            meta[key] = value
    return meta


def _rows(path) -> pd.DataFrame:
    lines = [ln for ln in path.read_text(encoding="utf-8").splitlines()
             if not ln.startswith("#")]
    return pd.read_csv(io.StringIO("\n".join(lines)))


def _focus_cli(tmp_path, capsys, *argv):
    args = add_focus_arguments(argparse.ArgumentParser()).parse_args(
        ["--output", str(tmp_path), "--quiet", *argv])
    code = run_focus_cli(args)
    captured = capsys.readouterr()
    (path,) = tmp_path.glob("*.csv")
    return code, captured, path


def _assert_rows_normalised_with(path, cal) -> None:
    """Every iteration row (not the summary) with a centre rate normalises it with ``cal``."""
    rows = _rows(path).iloc[:-1]
    both = rows[C.RATE].notna() & rows[C.INTENSITY].notna()
    expected = cal.normalise_rate(rows.loc[both, C.RATE].to_numpy(dtype=float))
    np.testing.assert_allclose(rows.loc[both, C.INTENSITY].to_numpy(dtype=float), expected,
                               rtol=1e-6, atol=1e-9)


def test_the_scenario_calibration_is_what_its_emitter_and_detector_give():
    scenario = make_scenario("dim", 0)
    cal = scenario_calibration(scenario, dwell_s=2e-3)
    emitter, sample = scenario.emitters[0], scenario.sample
    np.testing.assert_allclose(cal.sigma_um, emitter.sigma_um)
    assert cal.peak_rate_cps == pytest.approx(emitter.peak_rate_cps, rel=0.02)  # dead time
    assert cal.background_cps == pytest.approx(
        sample.background_cps + sample.detector.dark_cps, rel=0.01)
    assert cal.dwell_s == 2e-3
    assert cal.shot_noise_snr == pytest.approx(scenario.target_snr, rel=0.05)
    # a field of emitters of unknown brightness: the bright end, ~ the survey benchmark's 200k
    field = scenario_calibration(make_scenario("field", 0))
    assert 150e3 < field.peak_rate_cps < 250e3


def test_focus_on_the_dim_scenario_uses_its_own_i_max_and_background(tmp_path, capsys, caplog):
    caplog.set_level(logging.INFO, logger="find_plugin")
    code, captured, path = _focus_cli(tmp_path, capsys, "--scenario", "dim", "--seed", "2")
    assert code == 0, captured.err
    truth = scenario_calibration(make_scenario("dim", 2), dwell_s=2e-3)
    meta = _metadata(path)
    assert float(meta["I_max used (cps)"]) == pytest.approx(truth.peak_rate_cps, rel=1e-5)
    assert float(meta["Background used (cps)"]) == pytest.approx(truth.background_cps, rel=1e-5)
    assert "[scenario dim]" in meta["Calibration"] and "[given]" not in meta["Calibration"]
    _assert_rows_normalised_with(path, truth)
    # said once in the log (shown with --verbose), never printed otherwise
    assert any("calibration: " in r.getMessage() and "scenario dim" in r.getMessage()
               for r in caplog.records)
    assert "calibration: sigma" not in captured.out + captured.err


def test_an_explicit_peak_rate_overrides_the_scenarios(tmp_path, capsys):
    code, captured, path = _focus_cli(tmp_path, capsys, "--scenario", "dim", "--seed", "2",
                                      "--peak-rate", "50000", "--max-iterations", "3")
    assert code == 0, captured.err
    meta = _metadata(path)
    truth = scenario_calibration(make_scenario("dim", 2), dwell_s=2e-3)
    assert float(meta["I_max used (cps)"]) == 50000.0
    assert float(meta["Background used (cps)"]) == pytest.approx(truth.background_cps, rel=1e-5)
    assert "I_max 50000 cps [given]" in meta["Calibration"]
    _assert_rows_normalised_with(path, type(truth)(sigma_um=truth.sigma_um, peak_rate_cps=50e3,
                                                   background_cps=truth.background_cps))


def test_blinking_through_the_cli_uses_its_scenario_and_says_so_with_verbose(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "find_plugin", "focus", "--scenario",
                           "blinking", "--seed", "1", "--output", str(tmp_path), "--quiet",
                           "--verbose"], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    (path,) = tmp_path.glob("*.csv")
    truth = scenario_calibration(make_scenario("blinking", 1), dwell_s=2e-3)
    meta = _metadata(path)
    assert float(meta["I_max used (cps)"]) == pytest.approx(truth.peak_rate_cps, rel=1e-5)
    assert float(meta["Background used (cps)"]) == pytest.approx(truth.background_cps, rel=1e-5)
    assert "calibration: sigma" in proc.stderr and "[scenario blinking]" in proc.stderr
    assert "calibration: sigma" not in proc.stdout
    _assert_rows_normalised_with(path, truth)


def test_procedures_fill_auto_values_from_their_scenario_and_hardware_keeps_the_defaults():
    track = TrackProcedure(sigma_z=0.5)  # scenario "drift"
    track.validate()
    cal, sources = track.calibration_sources()
    assert cal.sigma_um == (0.12, 0.10, 0.5)
    assert sources["sigma"] == "given, else scenario drift"
    assert sources["I_max"] == sources["background"] == "scenario drift"
    survey = SurveyProcedure()
    survey.validate()
    assert survey.calibration().dwell_s == pytest.approx(10e-3)
    assert survey.calibration_sources()[1]["I_max"] == "scenario field"
    real = FocusProcedure(stage_address="socket://127.0.0.1:1",
                          counter_address="socket://127.0.0.1:2", background=0.0)
    real.validate()
    cal, sources = real.calibration_sources()
    assert real.simulated_scenario() is None
    assert cal.sigma_um == HARDWARE_DEFAULTS.sigma_um
    assert cal.peak_rate_cps == HARDWARE_DEFAULTS.peak_rate_cps and cal.background_cps == 0.0
    assert sources == {"sigma": "default", "I_max": "default", "background": "given"}


@pytest.mark.parametrize(("argv", "words"), [
    (["--peak-rate", "0"], "--peak-rate = 0.0: must be a finite number in [1, 1e+08] cps"),
    (["--background", "-1"], "--background = -1.0: must be a finite number in [0, 1e+08]"),
    (["--sigma", "0"], "--sigma (x) = 0.0: must be a finite number in [0.001, 10] um"),
])
def test_a_typed_value_is_never_auto(tmp_path, capsys, argv, words):
    args = add_focus_arguments(argparse.ArgumentParser()).parse_args(
        ["--output", str(tmp_path), "--quiet", *argv])
    assert run_focus_cli(args) == 2
    assert words in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
