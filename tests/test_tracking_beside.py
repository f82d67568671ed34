"""Tracking beside the user's own measurement: the example ODMR-like sweep keeps its rate
with KeepFocused and loses it without (the emitter drifts 5 nm/s laterally out of focus)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from find_plugin.hardware import open_hardware
from find_plugin.loops.options import FocusOptions
from find_plugin.loops.track import KeepFocused
from find_plugin.sim.scenarios import scenario_calibration

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "odmr_refocus.py"


def _example():
    spec = importlib.util.spec_from_file_location("odmr_refocus", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("refocus_on", [True, False])
def test_the_sweep_keeps_its_rate_only_when_refocusing(refocus_on):
    """60 simulated s (300 nm of drift, 2.5 lateral sigma): with refocusing every 10 s every
    sweep keeps >= 0.85 of the in-focus rate and the last quarter >= 0.9 on average; without,
    the last quarter falls under 0.5. The test fails when refocusing is off."""
    out = _example().odmr_run(60.0, refocus_on=refocus_on, seed=2)
    s = np.array(out["sweep_intensity"])
    late = s[-len(s) // 4:].mean()
    if refocus_on:
        assert out["refocuses"] >= 5
        assert s.min() >= 0.85 and late >= 0.9, (s.min(), late)
    else:
        assert out["refocuses"] == 0 and late < 0.5, late


def test_keep_focused_refocuses_when_the_rate_drops():
    hw = open_hardware(scenario="drift", seed=3)
    try:
        cal = scenario_calibration(hw.microscope.scenario)
        with KeepFocused(hw.stage, hw.counter, cal, every_s=None, below=0.8,
                         options=FocusOptions(max_iterations=30, clock=hw.clock)) as keep:
            assert keep.refocuses == 1  # on entry
            assert not keep.check(100e3) and keep.reference_cps == 100e3
            assert not keep.check(85e3)
            assert keep.check(70e3) and keep.refocuses == 2  # under 0.8 of the reference
            assert keep.reference_cps is None  # the next rate is the new reference
    finally:
        hw.close()
    with pytest.raises(ValueError):
        KeepFocused(None, None, cal, below=1.5)
