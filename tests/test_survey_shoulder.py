"""A listed dim emitter beside a brighter listed neighbour, in its shoulder (loops/
survey_shoulder.py): located by the fit of the two when its focus climbed to the neighbour, over
the real drivers and emulators; never claimed where no emitter is."""

from __future__ import annotations

import numpy as np
import pytest

from find_plugin.core import PAPER_SIGMA_UM, Calibration, TargetZone
from find_plugin.core.survey.drift import DriftTracker
from find_plugin.core.survey.widths import WidthPopulation
from find_plugin.hardware import open_hardware
from find_plugin.loops import columns as C
from find_plugin.loops.emitters import EmitterTarget
from find_plugin.loops.options import SurveyOptions
from find_plugin.loops.safety import SafeCounter, SafeStage
from find_plugin.loops.survey import survey
from find_plugin.loops.survey_shoulder import ShoulderStage, locate_in_shoulder, worth_locating
from find_plugin.sim.sample import Detector, Emitter, Sample
from find_plugin.sim.scenarios import Scenario

S = np.array(PAPER_SIGMA_UM)
CAL = Calibration(peak_rate_cps=200e3, background_cps=1100.0, dwell_s=10e-3)
ZONE = TargetZone(0.1)


def _scene(seed: int, *, own_there: bool = True, toward: float = 1.0):
    """The dim emitter (25-50 kcps) at 50 µm and one 3-7 times brighter 2.0-2.8 sigma off; the
    dim one's listing ``toward`` sigmas towards the bright one (plus 0.3 sigma noise)."""
    rng = np.random.default_rng(seed)
    own = np.array([50.0, 50.0, 50.0])
    phi, d = rng.uniform(0, 2 * np.pi), rng.uniform(2.0, 2.8)
    a, ratio = rng.uniform(25e3, 50e3), rng.uniform(3, 7)
    other = own + S * [d * np.cos(phi), d * np.sin(phi), rng.uniform(-0.4, 0.4)]
    emitters = [Emitter(other, a * ratio, PAPER_SIGMA_UM, name="E1")]
    if own_there:
        emitters.insert(0, Emitter(own, a, PAPER_SIGMA_UM, name="E0"))
    sample = Sample(emitters, 1000.0, Detector(dark_cps=100.0), None, seed=seed)
    scenario = Scenario(name="shoulder", seed=seed, sample=sample, emitters=emitters,
                        start_um=own.copy(), dwell_s=10e-3, description="")
    axis = np.array([np.cos(phi), np.sin(phi), 0.0])
    listed = [EmitterTarget("C0", tuple(own + S * (rng.normal(0, 0.3, 3) + toward * axis)
                                        * [1, 1, 0])),
              EmitterTarget("C1", tuple(other + S * rng.normal(0, 0.3, 3) * [1, 1, 0]))]
    return scenario, own, other, listed


def _survey(seed: int, **kw):
    scenario, own, _, listed = _scene(seed, **kw)
    hw = open_hardware(scenario=scenario, seed=seed)
    try:
        done = survey(hw.stage, hw.counter, CAL, listed, method="ml-placed",
                      options=SurveyOptions(trace_periods=100, clock=hw.clock,
                                            follow_drift=False, drift_tracker=DriftTracker(
                                                measurement_sigma_um=0.3 * S)))
    finally:
        hw.close()
    row = done.rows[0]
    u = (np.array([row[C.FINAL_X], row[C.FINAL_Y], row[C.FINAL_Z]]) - own) / S
    return row, u


@pytest.mark.parametrize("seed", [505, 509])
def test_survey_locates_the_dim_emitter_in_the_shoulder(seed: int) -> None:
    """Its focus climbs to the bright neighbour (its start is a sigma towards it); the row is
    the dim emitter's, focused in its zone, said to be located beside the neighbour."""
    row, u = _survey(seed)
    assert row[C.OUTCOME] == "focused", row[C.REASON]
    assert "shoulder" in row[C.REASON] and "C1" in row[C.REASON]
    assert ZONE.contains(u)
    # its own I_max: the neighbour's modelled light taken off (25-50 kcps)
    assert 15e3 < row[C.I_MAX] < 60e3


def test_survey_claims_nothing_where_no_emitter_is() -> None:
    """Listed, but not there: the focus climbs to the neighbour and the fit finds no emitter
    beside it, so the row stays "neighbour"."""
    row, _ = _survey(505, own_there=False)
    assert row[C.OUTCOME] == "neighbour"
    assert row[C.NEIGHBOUR] == "C1"


def _rig(hw) -> ShoulderStage:
    return ShoulderStage(SafeStage(hw.stage, max_step_um=5.0), SafeCounter(hw.counter, 5e6),
                         CAL, inside=lambda p: True, settle_timeout_s=5.0,
                         should_stop=lambda: False, trace_periods=20, trace_dwell_s=10e-3,
                         now=hw.clock.now)


@pytest.mark.parametrize("own_there", [True, False])
def test_locate_in_shoulder_over_the_emulators(own_there: bool) -> None:
    """From a start 0.4 sigma off and the neighbour's true peak: located within 0.25 sigma
    (lateral) and its zone, or, without the emitter, not located and the stage left in place."""
    scenario, own, other, _ = _scene(21, own_there=own_there)
    start = own + S * [0.3, -0.25, 0.0]
    assert worth_locating(start, other, CAL)
    hw = open_hardware(scenario=scenario, seed=21)
    try:
        found = locate_in_shoulder(_rig(hw), start, other, WidthPopulation())
    finally:
        hw.close()
    assert found is not None
    if own_there:
        assert found.located, found.reason
        u = (found.final_um - own) / S
        assert np.hypot(u[0], u[1]) < 0.25 and ZONE.contains(u)
        assert found.measurements >= 3 * 12 + 20  # three rounds, the trace
    else:
        assert not found.located
        assert "no emitter beside" in found.reason


def test_worth_locating_only_in_a_shoulders_reach() -> None:
    start = np.array([50.0, 50.0, 50.0])
    for d, want in ((0.3, False), (1.0, True), (3.0, True), (4.0, False)):
        assert worth_locating(start, start + S * [d, 0.0, 0.0], CAL) is want
