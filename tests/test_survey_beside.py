"""A neighbour a scan's list missed, located beside a focused emitter by its shape test, is
queued and focused as a target of its own (loops/survey_beside.py, loops/survey.py's queue on
the simulator: real drivers over the emulators).

The case is a coarse scan's merged candidate: two emitters about two lateral sigmas apart, one
of them 1.3-1.8 axial sigmas out of the other's plane, listed once. Fixed seeds; the tolerances
are binomial over the cases.
"""

from __future__ import annotations

import numpy as np

from find_plugin.core import PAPER_SIGMA_UM, Calibration, TargetZone
from find_plugin.core.survey.drift import DriftTracker
from find_plugin.hardware import open_hardware
from find_plugin.loops import columns as C
from find_plugin.loops.emitters import EmitterTarget
from find_plugin.loops.options import SurveyOptions
from find_plugin.loops.survey import survey
from find_plugin.sim.sample import Detector, Emitter, Sample
from find_plugin.sim.scenarios import Scenario

SIGMA = np.array(PAPER_SIGMA_UM)  # µm
CAL = Calibration(peak_rate_cps=200e3, background_cps=1100.0, dwell_s=10e-3)
ZONE = TargetZone(0.1)


def _scene(seed: int) -> Scenario:
    """Two steady emitters (120-200 kcps): E0 at (50, 50, 50) µm and E1 2.6-3 lateral sigmas
    off, 0.5-1.5 axial sigmas deeper or shallower (its own peak, which the list missed)."""
    rng = np.random.default_rng(seed)
    own = np.array([50.0, 50.0, 50.0])
    d, phi = rng.uniform(2.6, 3.0), rng.uniform(0.0, 2.0 * np.pi)
    depth = rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.5)
    other = own + SIGMA * [d * np.cos(phi), d * np.sin(phi), depth]
    emitters = [Emitter(own, float(rng.uniform(120e3, 200e3)), PAPER_SIGMA_UM, name="E0"),
                Emitter(other, float(rng.uniform(120e3, 200e3)), PAPER_SIGMA_UM, name="E1")]
    sample = Sample(emitters, 1000.0, Detector(dark_cps=100.0), None, seed=seed)
    return Scenario(name="beside", seed=seed, sample=sample, emitters=emitters,
                    start_um=own.copy(), dwell_s=10e-3, description="an emitter beside another")


def _survey(seed: int, queue: bool):
    """Survey the scene's one listed candidate (0.2 sigma off E0): the rows and the truth."""
    scenario = _scene(seed)
    own = scenario.emitters[0].position_um
    hw = open_hardware(scenario=scenario, seed=seed)
    try:
        out = survey(hw.stage, hw.counter, CAL,
                     [EmitterTarget("C0", tuple(own + SIGMA * [0.2, -0.1, 0.1]))],
                     options=SurveyOptions(trace_periods=10, clock=hw.clock, follow_drift=False,
                                           queue_beside=queue,
                                           drift_tracker=DriftTracker(
                                               measurement_sigma_um=0.3 * SIGMA)))
    finally:
        hw.close()
    return out.rows, np.array([e.position_um for e in scenario.emitters])


def _zones(row, truth) -> list[int]:
    at = np.array([row[C.FINAL_X], row[C.FINAL_Y], row[C.FINAL_Z]], dtype=float)
    return [k for k in range(len(truth)) if ZONE.contains((at - truth[k]) / SIGMA)]


def test_a_neighbour_the_list_missed_is_queued_and_focused():
    """8 scenes: a queued ``C0.n`` row that ends on E1 (focused, or a pair it cannot separate
    from E0) in >= 3 (measured 5: 3 focused, 2 unresolved); C0's row first; every focused row
    in the zone of its own emitter, no emitter claimed twice."""
    on_e1 = 0
    for seed in range(8):
        rows, truth = _survey(40 + seed, queue=True)
        assert [r[C.NAME] for r in rows][:1] == ["C0"]
        claimed = [_zones(r, truth) for r in rows if r[C.OUTCOME] == "focused"]
        assert all(len(z) == 1 for z in claimed), (seed, rows)
        assert len({z[0] for z in claimed}) == len(claimed)  # never one emitter twice
        on_e1 += any(r[C.NAME] == "C0.n" and _zones(r, truth) == [1] for r in rows)
    assert on_e1 >= 3


def test_a_users_list_gets_no_rows_it_did_not_list():
    """Without ``queue_beside`` (a user's list) the light beside C0 is not queued: one row."""
    rows, _ = _survey(40, queue=False)
    assert [r[C.NAME] for r in rows] == ["C0"]


def _verdict(members_um, amplitudes_cps, kind: str = "beside"):
    from find_plugin.loops.shape_verdict import ShapeVerdict

    return ShapeVerdict(kind, None, 0, 0, members_um=np.asarray(members_um, dtype=float),
                        amplitudes_cps=np.asarray(amplitudes_cps, dtype=float), near_member=0)


class _Travel:
    @staticmethod
    def limits_um():
        return np.zeros(3), np.full(3, 100.0)


def test_the_queued_target_is_listed_in_the_candidates_frame_and_only_when_nobodys():
    """beside_target: the neighbour (µm, where it is now) minus the candidate's drift
    correction, at the candidate's listed time; nothing for a listed or dim neighbour, another
    verdict, a queued target's own neighbour or a position outside the travel."""
    from find_plugin.loops.survey_beside import beside_target
    from find_plugin.loops.survey_listing import SurveyListing

    own, other = np.array([50.0, 50.0, 50.0]), np.array([50.3, 50.0, 50.5])
    drift = np.array([1.0, -0.5, 0.2])
    with SurveyListing([EmitterTarget("C0", tuple(own - drift)),
                        EmitterTarget("C9", (60.0, 60.0, 50.0))]) as listing:
        args = (12.5, drift, listing, PAPER_SIGMA_UM, _Travel())
        [queued] = beside_target("C0", _verdict([own, other], [100e3, 60e3]), *args)
        assert queued.name == "C0.n" and queued.listed_time_s == 12.5
        np.testing.assert_allclose(queued.position, other - drift)
        assert beside_target("C0", _verdict([own, other], [100e3, 20e3]), *args) == []
        assert beside_target("C0", _verdict([own, other], [100e3, 60e3], "pair"), *args) == []
        assert beside_target("C0.n", _verdict([own, other], [100e3, 60e3]), *args) == []
        far = [own, [50.0, 50.0, 101.0]]
        assert beside_target("C0", _verdict(far, [100e3, 60e3]), *args) == []
        listing.extend([queued])
        assert beside_target("C0", _verdict([own, other], [100e3, 60e3]), *args) == []


def test_a_queued_target_names_the_candidate_it_was_found_beside():
    """queued_from: ``C097.n`` / ``C097.n2`` come from C097, whose listing is then no rival
    for their focus (its row has ended on its own peak); other names from none."""
    from find_plugin.loops.survey_beside import queued_from
    from find_plugin.loops.survey_listing import SurveyListing
    from find_plugin.loops.survey_place import judge_place

    assert queued_from("C097.n") == "C097" and queued_from("C097.n2") == "C097"
    assert queued_from("C097") == queued_from("C097.b") == queued_from(".n") == ""
    # a merged candidate listed between the two emitters: the queued focus on the second one
    # is nearer its own start, but not by the margin a rival listing asks for
    own, second = np.array([50.0, 50.0, 50.0]), np.array([50.3, 50.0, 50.0])
    with SurveyListing([EmitterTarget("C097", tuple(0.5 * (own + second))),
                        EmitterTarget("C097.n", tuple(second))]) as listing:
        def judged(explained: str) -> str:
            return judge_place("C097.n", second + [0.02, 0.0, 0.0], second, np.zeros(3),
                               np.full(3, 0.01), listing, sigma_um=PAPER_SIGMA_UM,
                               searched_radius=None, explained=explained).kind
        assert judged("") == "ambiguous"
        assert judged(queued_from("C097.n")) == "own"


def test_a_beside_row_is_recorded_at_the_fitted_lateral_position_and_the_probed_depth(
        monkeypatch):
    """The row of an emitter located beside a neighbour (1.3-1.8 axial sigmas deeper here)
    ends at the fit's lateral position of the emitter and at the depth the two axial probes
    centre there, within 0.2 axial sigmas of the emitter's (the fit's depth is a Gaussian axial
    model's, which an aberrated PSF breaks: benchmarks/survey_aberrated.py seed 34's E024
    ended 0.54 axial sigmas deep with it; the focus's depth is pulled by the deeper neighbour:
    discovery seed 3141's E120 ended 0.46 deep with it)."""
    import find_plugin.loops.survey_emitter as survey_emitter

    seen, centred = [], []
    real_shape, real_centre = survey_emitter.measure_shape, survey_emitter.centre_depth

    def spy_shape(*args, **kwargs):
        verdict = real_shape(*args, **kwargs)
        seen.append(verdict)
        return verdict

    def spy_centre(*args, **kwargs):
        done = real_centre(*args, **kwargs)
        centred.append((np.array(args[3], dtype=float), done[0]))
        return done

    monkeypatch.setattr(survey_emitter, "measure_shape", spy_shape)
    monkeypatch.setattr(survey_emitter, "centre_depth", spy_centre)
    checked = 0
    for seed in range(40, 44):
        seen.clear()
        centred.clear()
        rows, truth = _survey(seed, queue=False)
        verdict = seen[0]
        if verdict is None or verdict.kind != "beside" or rows[0][C.OUTCOME] != "focused":
            continue
        member = verdict.members_um[verdict.near_member]
        at = np.array([rows[0][C.FINAL_X], rows[0][C.FINAL_Y], rows[0][C.FINAL_Z]])
        assert np.allclose(at[:2], member[:2], atol=1e-3), (seed, at, member)
        # centred from the fitted member, and the row ends where the centring ended
        assert centred and np.allclose(centred[0][0], member, atol=1e-3), (seed, centred)
        assert np.allclose(at, centred[0][1], atol=1e-3), (seed, at, centred)
        assert abs(at[2] - truth[0][2]) < 0.2 * SIGMA[2], (seed, at, truth[0])
        checked += 1
    assert checked >= 2
