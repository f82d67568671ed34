"""A listed name whose row was claimed focused on another peak is no rival of a later focus
(loops/survey_place.py: claimed_elsewhere; the listing's claims, kept on resume too)."""

from __future__ import annotations

import numpy as np

from find_plugin.core import PAPER_SIGMA_UM
from find_plugin.loops import columns as C
from find_plugin.loops.emitters import EmitterTarget
from find_plugin.loops.survey_listing import SurveyListing
from find_plugin.loops.survey_place import (
    CLAIM_REACH,
    SAME_PEAK,
    ListedPositions,
    PeakRegistry,
    claimed_elsewhere,
    judge_place,
)

SIGMA = np.array(PAPER_SIGMA_UM)
HERE = np.array([50.0, 50.0, 50.0])


def test_claimed_on_another_peak_within_reach_only() -> None:
    claims = PeakRegistry()
    claims.add("ON", HERE + SIGMA * [0.5 * SAME_PEAK, 0, 0], np.zeros(3))
    claims.add("BESIDE", HERE + SIGMA * [1.5, 0, 0], np.zeros(3))
    claims.add("FAR", HERE + SIGMA * [CLAIM_REACH + 1.0, 0, 0], np.zeros(3))
    assert claimed_elsewhere(claims, HERE, np.zeros(3), SIGMA) == {"BESIDE"}
    # the drift since: the sample has moved 1.5 sigma, so BESIDE's emitter is 3 sigma off now
    # and a focus there is on its peak; ON's is 1.05 sigma off, FAR's 3.5 (within reach)
    drift = SIGMA * [1.5, 0, 0]
    assert claimed_elsewhere(claims, HERE + 2 * drift, drift, SIGMA) == {"ON", "FAR"}


def _judge(explained=()):
    """A focus 0.6 sigma from its start and 0.7 from a rival's listing (ambiguous)."""
    start = HERE + SIGMA * [0.6, 0.0, 0.0]
    listed = ListedPositions([("A", start), ("B", HERE - SIGMA * [0.7, 0.0, 0.0])])
    return judge_place("A", HERE, start, np.zeros(3), SIGMA, listed, sigma_um=SIGMA,
                       searched_radius=None, explained=explained)


def test_a_rival_claimed_elsewhere_leaves_the_focus_its_own() -> None:
    assert _judge().kind == "ambiguous"
    assert _judge({"B"}).kind == "own"
    assert _judge("B").kind == "own"  # one name, as a queued target's candidate is given
    assert _judge({"C"}).kind == "ambiguous"


def test_a_resumed_focused_row_is_a_claim_and_a_pair_row_is_not() -> None:
    listing = SurveyListing([EmitterTarget("E1", tuple(HERE)),
                             EmitterTarget("E2", tuple(HERE + SIGMA * [1.5, 0, 0]))])
    try:
        def row(name, outcome, at):
            p = HERE + SIGMA * np.asarray(at, dtype=float)
            return {C.NAME: name, C.OUTCOME: outcome, C.FINAL_X: p[0], C.FINAL_Y: p[1],
                    C.FINAL_Z: p[2], **{c: 0.0 for c in C.DRIFT_COLUMNS},
                    **{c: 0.0 for c in C.LIST_OFFSET_COLUMNS}}
        listing.keep_resumed([row("E1", "focused", [0, 0, 0]),
                              row("E2", "pair (unresolved)", [1.5, 0, 0])])
        elsewhere = claimed_elsewhere(listing.claims, HERE + SIGMA * [3.0, 0, 0], np.zeros(3),
                                      SIGMA)
        assert elsewhere == {"E1"}
        assert listing.peaks.same_peak(HERE + SIGMA * [1.5, 0, 0], np.zeros(3), SIGMA) == "E2"
    finally:
        listing.close()
