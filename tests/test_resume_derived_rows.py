"""A resumed survey keeps every row the earlier run made for what it lists: the listed names'
rows, and those of names derived from them (a resolved pair's partner ``<name>.b``, a queued
neighbour ``<candidate>.n`` and its partner ``<candidate>.n.b``); the peaks those rows ended on
are this run's peaks too, so that a focus after the resume that ends on one is not a second
claim on it (loops/survey_listing.py, loops/row_names.py)."""

from __future__ import annotations

import numpy as np

from find_plugin.core import PAPER_SIGMA_UM
from find_plugin.loops import columns as C
from find_plugin.loops.emitters import EmitterTarget
from find_plugin.loops.row_names import listed_root
from find_plugin.loops.survey_listing import SurveyListing
from find_plugin.loops.survey_rows import partner_name

SIGMA = np.asarray(PAPER_SIGMA_UM)


def _row(name: str, outcome: str, final_um, drift_um=(0.0, 0.0, 0.0),
         offset_um=(0.0, 0.0, 0.0)) -> dict:
    row = {C.NAME: name, C.OUTCOME: outcome}
    row.update(zip((C.FINAL_X, C.FINAL_Y, C.FINAL_Z), map(float, final_um), strict=True))
    row.update(zip(C.DRIFT_COLUMNS, map(float, drift_um), strict=True))
    row.update(zip(C.LIST_OFFSET_COLUMNS, map(float, offset_um), strict=True))
    return row


def test_the_derived_names_come_from_their_listed_name():
    assert listed_root("C012") == "C012"
    assert listed_root("C012.b") == "C012"
    assert listed_root("C012.n") == "C012"
    assert listed_root("C012.n2.b") == "C012"
    assert listed_root("E7.pair") == "E7"
    assert listed_root("NV.5") == "NV.5"  # a listed name with a dot: no derived suffix
    assert listed_root(".n") == ".n"
    names = {"A", "A.b"}
    assert listed_root(partner_name("A", names)) == "A"  # A.c


def test_a_resume_keeps_the_partners_and_queued_neighbours_rows_and_drops_others():
    listing = SurveyListing([EmitterTarget("C001", (10.0, 10.0, 50.0)),
                             EmitterTarget("C002", (20.0, 10.0, 50.0))])
    try:
        listing.keep_resumed([
            _row("C001", "focused", (10.0, 10.0, 50.0)),
            _row("C001.b", "focused", (10.3, 10.0, 50.1)),
            _row("C001.n", "focused", (12.0, 10.0, 50.0)),
            _row("C001.n.b", "focused", (12.3, 10.0, 50.0)),
            _row("C001", "not focused", (0.0, 0.0, 0.0)),  # a later copy: the first counts
            _row("X9", "focused", (30.0, 10.0, 50.0)),  # not of this list
            _row("C002.b", "focused", (20.3, 10.0, 50.0)),
        ])
        kept = [r[C.NAME] for r in listing.resumed_rows()]
        assert kept == ["C001", "C001.b", "C001.n", "C001.n.b", "C002.b"]
        assert [r[C.OUTCOME] for r in listing.resumed_rows()][0] == "focused"
        for name in kept:
            assert listing.surveyed(name)
        assert not listing.surveyed("X9") and not listing.surveyed("C002")
        assert listing.n_resumed == 5 and listing.n_resumed_listed == 1
    finally:
        listing.close()


def test_a_resumed_rows_peak_is_this_runs_peak_in_the_listing_frame():
    """A row that ended at (10.5, 10, 50) µm with 0.4 µm of x drift and a 0.1 µm list offset
    since listing left its peak at 10.0 in the listing's frame: a focus now at 10.52 with the
    same correction is on it; a row that did not end on a peak (not focused) leaves none."""
    listing = SurveyListing([EmitterTarget("C001", (10.0, 10.0, 50.0)),
                             EmitterTarget("C002", (14.0, 10.0, 50.0))])
    try:
        listing.keep_resumed([
            _row("C001", "focused", (10.5, 10.0, 50.0), drift_um=(0.4, 0.0, 0.0),
                 offset_um=(0.1, 0.0, 0.0)),
            _row("C002", "not focused", (14.0, 10.0, 50.0)),
        ])
        correction = np.array([0.5, 0.0, 0.0])
        assert listing.peaks.same_peak([10.52, 10.0, 50.0], correction, SIGMA) == "C001"
        assert listing.peaks.same_peak([10.52, 10.0, 50.0], np.zeros(3), SIGMA) == ""
        assert listing.peaks.same_peak([14.0, 10.0, 50.0], np.zeros(3), SIGMA) == ""
    finally:
        listing.close()
