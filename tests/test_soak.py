"""A quick soak: a short simulated survey with faults injected at random through
the real SurveyProcedure, drivers and emulators completes every emitter and loses no row."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from find_plugin.bench import faults, soak
from find_plugin.instruments.pi_gcs import GCSError, PIGCSController
from find_plugin.loops.survey import read_survey_rows
from find_plugin.sim.adapter import EmulatorAdapter
from find_plugin.sim.clock import SimClock
from find_plugin.sim.e727 import E727Emulator


def test_faulty_link_drops_garbles_and_delays_one_reply():
    emulator = E727Emulator(SimClock())
    link = faults.FaultyLink(emulator, np.random.default_rng(0))
    controller = PIGCSController(EmulatorAdapter(link, 0.02, read_termination="\n"),
                                 axes=("1", "2", "3"))
    assert controller.error == 0
    link.arm("drop", 1)
    with pytest.raises(GCSError):
        controller.positions()
    assert link.fired
    link.arm("delay_short", 1)
    link_delay = faults.DELAY_SHORT_S
    assert link_delay < 0.02
    assert set(controller.positions()) == {"1", "2", "3"}  # late but within the timeout
    link.arm("action", 1, lambda: emulator.inject_error(7))
    with pytest.raises(GCSError) as info:
        controller.set_servo(True)
    assert info.value.code == 7 and link.fired


def test_quick_soak_completes_every_emitter_and_loses_no_row(tmp_path):
    result = soak.run_soak(30, seed=1, fault_rate=0.5, directory=tmp_path, trace_memory=False,
                           max_iterations=15, trace_periods=10)
    s = result["summary"]
    assert s["emitters done"] == s["emitters attempted"] == s["rows on disk"] == 30
    assert s["rows lost"] == 0 and s["duplicate rows"] == 0
    assert s["data lines"] == 30  # every line of the CSV is a complete row
    assert s["moves outside travel"] == 0 and s["moves audited"] > 30 * 8
    assert s["final stage target inside travel"]
    assert s["faults injected"] >= 8 and s["faults survived"] == s["faults injected"]
    rows = read_survey_rows(result["csv"])
    assert sorted(r["Name"] for r in rows) == [f"E{k:04d}" for k in range(30)]
    assert s["focused fraction (no fault, not blinking)"] >= 0.8
    assert [m["emitters done"] for m in result["memory"]][-1] == 30


def test_soak_command_writes_markdown_and_json(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    soak.add_arguments(parser)
    args = parser.parse_args(["--emitters", "4", "--seed", "2", "--json",
                              str(tmp_path / "s.json"), "--markdown", str(tmp_path / "s.md"),
                              "--output", str(tmp_path / "csv"), "--fault-rate", "0"])
    assert soak.run(args) == 0
    text = (tmp_path / "s.md").read_text(encoding="utf-8")
    assert "| rows lost | 0 |" in text and "## Memory" in text and "| 100 % |" in text
    assert (tmp_path / "s.json").exists() and "rows lost" in capsys.readouterr().out
    args = parser.parse_args(["--emitters", "0"])
    assert soak.run(args) == 2
