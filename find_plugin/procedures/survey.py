"""SurveyProcedure: focus on every emitter of a list (or of a region it scans first), one
summary row each, resumable.

``Region`` X0,Y0,X1,Y1 (µm) replaces the list: a coarse scan of that region at ``Scan z``
finds the candidates (:func:`~find_plugin.loops.discover.discover`), written beside the
output CSV as ``<stem>_candidates.csv`` (an emitter list) and ``<stem>_map.npz`` (the coarse
map), and the survey runs on them; a resumed region survey re-reads the earlier run's
candidates instead of scanning again, and the neighbours the earlier run queued beside them
(``<stem>_queued.csv``, written as they are queued: :mod:`.survey_queue`). The survey
follows the sample drift (``Follow drift``, optionally re-focusing a reference emitter every
``Reference interval``) and searches around a start without signal (``Search``).
:meth:`SurveyProcedure.write_report` writes the HTML report.
``Emitter list`` "" on the simulator generates the "field" scenario's coarse list and writes it
next to the output CSV (``<output stem>_emitters.csv``). ``Resume from`` names an earlier
(interrupted) survey CSV: its complete rows, and those of its numbered siblings
(``k.csv``, ``k_1.csv``, ``k_2.csv``: what earlier resumes of it wrote), are copied first into
this run's CSV and those emitters are skipped, so the new file holds exactly one row per
emitter (with the rows of their resolved pairs' partners and queued neighbours, whose peaks a
focus after the resume is judged against as it is against its own rows'). Every listed
position is checked against the opened stage's travel in ``prepare()``,
before the CSV is made.

Memory: the list is read once, streaming, into an on-disk
:class:`~find_plugin.loops.survey_listing.SurveyListing`
(:func:`~find_plugin.loops.emitter_listing.emitter_listing`, which keeps it for the later reads
of the same file: a pipe works), and so are the rows a resume copies; the procedure holds
nothing per listed target or resumed row in memory (:attr:`SurveyProcedure.targets` and
:attr:`SurveyProcedure.previous_rows` read them back from the listing).
"""

from __future__ import annotations

import dataclasses
import logging
import tempfile
from collections.abc import Iterator
from pathlib import Path

from pymeasure.experiment import (
    BooleanParameter,
    FloatParameter,
    IntegerParameter,
    ListParameter,
    Metadata,
    Parameter,
)

from ..core import Calibration
from ..core.survey.scan import scan_cost
from ..io.checked import atomic_path, write_atomic
from ..loops import columns as C
from ..loops.discover import discover
from ..loops.emitter_listing import emitter_listing, text_listing
from ..loops.emitters import EmitterTarget
from ..loops.options import (
    DEFAULT_DWELL_S,
    DEFAULT_PIXEL_UM,
    DiscoverOptions,
    RegionError,
    SurveyOptions,
    check_region,
)
from ..loops.survey import HARDWARE_FAULTS, SURVEY_KNOWLEDGE, survey
from ..loops.survey_csv import iter_survey_rows
from ..loops.survey_listing import SurveyListing
from .base import SCENARIOS, FindProcedure
from .resume_check import ResumeMismatch, check_resumable
from .survey_queue import QUEUE_SUFFIX, QueueFile, listing_with_queue
from .survey_resume import iter_resume_rows, resume_family
from .survey_resume import read_resume_rows as read_resume_rows  # importable from here
from .validation import AutoFloatParameter, AutoIntegerParameter, ParameterError

log = logging.getLogger(__name__)


#: the default limit of a region scan's estimated time (h)
MAX_SCAN_HOURS = 2.0


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.1f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def _size(n_bytes: float) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n_bytes >= scale:
            return f"{n_bytes / scale:.1f} {unit}"
    return f"{n_bytes:.0f} B"


def parse_region(text: str) -> tuple[float, float, float, float] | None:
    """Return the region X0,Y0,X1,Y1 (µm) of ``text`` ("" -> None), checked by
    :func:`~find_plugin.loops.discover.check_region`; raises ParameterError naming the field."""
    text = str(text).strip()
    if not text:
        return None
    try:
        return check_region(text.replace(";", ",").split(","))
    except RegionError as exc:
        raise ParameterError("region", "Region", text, exc.expected) from None


class SurveyProcedure(FindProcedure):
    """Survey a list of emitters (or the candidates a coarse scan of a region finds) with fixed
    FiND parameters (paper Fig. 4), following the drift and searching around lost starts."""

    scenario = ListParameter("Scenario", choices=SCENARIOS, default="field")
    emitter_file = Parameter("Emitter list", default="",
                             description="CSV name,x_um,y_um,z_um; empty = simulated field")
    resume_from = Parameter("Resume from", default="",
                            description="an interrupted survey CSV to complete")
    snr = AutoFloatParameter("SNR", default=0.0, minimum=0.0, maximum=1e6, auto_value=0.0,
                             auto_text="auto",
                             description="assumed SNR per dwell (0: from the counts; the "
                                         "paper's FiND-6 survey chose the low end, 10)")
    dwell = FloatParameter("Dwell", units="s", default=10e-3, minimum=1e-5, maximum=10.0)
    max_iterations = IntegerParameter("Max iterations", default=30, minimum=1, maximum=100000)
    trace_periods = IntegerParameter("Trace periods", default=100, minimum=0, maximum=1000000)
    transit_step = FloatParameter("Transit step", units="um", default=10.0, minimum=0.01,
                                  maximum=100.0)
    region = Parameter("Region", default="",
                       description="X0,Y0,X1,Y1 in um: scan this region for the emitters "
                                   "instead of reading a list (empty: use the list)")
    scan_z = AutoFloatParameter("Scan z", units="um", default=-1.0, minimum=-1.0, maximum=1e4,
                                auto_value=-1.0, auto_text="stage z",
                                description="focal plane of the coarse scan (-1: the stage's "
                                            "z; the header says 'stage z')")
    scan_pixel_x = FloatParameter("Scan pixel x", units="um", default=DEFAULT_PIXEL_UM[0],
                                  minimum=0.01, maximum=10.0)
    scan_pixel_y = FloatParameter("Scan pixel y", units="um", default=DEFAULT_PIXEL_UM[1],
                                  minimum=0.01, maximum=10.0)
    scan_dwell = FloatParameter("Scan dwell", units="s", default=DEFAULT_DWELL_S, minimum=1e-5,
                                maximum=10.0)
    max_scan_hours = FloatParameter("Max scan hours", units="h", default=MAX_SCAN_HOURS,
                                    minimum=1e-4, maximum=1e4,
                                    description="refuse a region scan estimated to take longer")
    follow_drift = BooleanParameter("Follow drift", default=True)
    reference_interval = AutoFloatParameter("Reference interval", units="s", default=0.0,
                                            minimum=0.0, maximum=1e6, auto_value=0.0,
                                            auto_text="never",
                                            description="re-focus a reference emitter this "
                                                        "often (0: never)")
    search = BooleanParameter("Search", default=True,
                              description="search around a start without signal")
    search_budget = AutoIntegerParameter("Search budget", default=0, minimum=0,
                                         maximum=100000, auto_value=0, auto_text="auto",
                                         description="measurements per search (0: automatic)")

    emitter_list_used = Metadata("Emitter list used", default="unknown")
    emitters_total = Metadata("Emitters", default=0)
    emitters_done_before = Metadata("Emitters already done", default=0)
    coarse_scan = Metadata("Coarse scan", default="-")

    DATA_COLUMNS = list(C.SURVEY_COLUMNS)
    KNOWLEDGE = SURVEY_KNOWLEDGE

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        #: the listed targets on disk (prepare(); after a region's scan, execute()), with the
        #: rows a resume copies: nothing per listed target or resumed row in memory
        self.listing: SurveyListing | None = None
        self._own_listing: SurveyListing | None = None  # made here: closed at shutdown
        self._queue: QueueFile | None = None  # the queue file, once a neighbour is queued
        self.generated_list: Path | None = None
        self.resumed_files: list[Path] = []
        self._generated_text: str | None = None
        self.summary_text = "survey not run"
        self.region_um: tuple[float, float, float, float] | None = None
        self.map_path: Path | None = None
        self.candidates_path: Path | None = None
        self.discovery = None
        self.measured_background_cps: float | None = None  # from a region's coarse map
        self.scan_estimate: str | None = None  # the region scan's cost, one line

    def _validate_more(self) -> None:
        """The emitter list (when given) reads cleanly; "Resume from" is a survey CSV."""
        listed = str(self.emitter_file).strip()
        region = parse_region(self.region)
        if region is not None and listed:
            raise ParameterError("region", "Region", str(self.region),
                                 "empty when an emitter list is given (give one of the two)")
        if region is not None:
            self.region_um = region
            self._check_scan_cost()
        elif listed:
            emitter_listing(listed)  # read once (EmitterListError: line and field), kept
        elif str(self.stage_address).strip().lower() != "simulated":
            raise ParameterError("emitter_file", "Emitter list", listed,
                                 "an emitter list CSV or a region (required on real hardware)")
        previous = str(self.resume_from).strip()
        if previous:
            path = Path(previous)
            if not path.is_file():
                raise ParameterError("resume_from", "Resume from", previous,
                                     "an existing survey CSV (no such file)")
            try:
                next(iter_survey_rows(path), None)  # its column line
            except (ValueError, UnicodeError) as exc:
                raise ParameterError("resume_from", "Resume from", previous,
                                     f"a survey CSV ({exc})") from None

    @property
    def targets(self) -> Iterator[EmitterTarget]:
        """Get the listed targets in their order, read from the listing (none without one)."""
        return self.listing.targets() if self._has_listing() else iter(())

    @property
    def previous_rows(self) -> Iterator[dict]:
        """Get the rows a resume copies (one per listed name), read from the listing."""
        return self.listing.resumed_rows() if self._has_listing() else iter(())

    def _has_listing(self) -> bool:
        """Return whether the listing is there to read (made, and not removed at shutdown)."""
        return self.listing is not None and not self.listing.closed

    def _prepare_more(self) -> None:
        """Read the emitter list (or the simulated field's) into the listing, every position
        checked against the opened stage's travel (EmitterListError naming the line and field),
        and the rows to resume (the named CSV and its numbered siblings) into it, before any
        file is made."""
        assert self.hardware is not None
        previous = str(self.resume_from).strip()
        self.resumed_files = resume_family(previous) if previous else []
        for path in self.resumed_files:  # columns, units, parameters: refused before any file
            try:
                check_resumable(path, self)
            except ResumeMismatch as exc:
                raise ParameterError("resume_from", "Resume from", str(path),
                                     f"a CSV of this same survey, but {exc.why}; resume with "
                                     "the options it was run with, or write to another "
                                     "output") from None
        self.listing = self._read_listing()
        if self.listing is None:  # found by the coarse scan in execute(), after the header
            self.emitters_total, self.emitters_done_before = "those the coarse scan finds", 0
            return
        self.listing.clear_survey()  # a list read before serves this run afresh
        self.listing.keep_resumed(iter_resume_rows(self.resumed_files))
        self.emitters_total = len(self.listing)
        self.emitters_done_before = self.listing.n_resumed_listed

    def _read_listing(self) -> SurveyListing | None:
        """Return the listing of the emitter list, of an earlier run's candidates (a resumed
        region survey), of the simulated field, or None (a region to scan first)."""
        assert self.hardware is not None
        listed = str(self.emitter_file).strip()
        if self.region_um is not None:
            self._check_region()
            return self._earlier_candidates_listing()
        if listed:
            listing = emitter_listing(listed, self.travel_um)
            self.emitter_list_used = listed
            return listing
        if self.hardware.microscope is None:
            raise ParameterError("emitter_file", "Emitter list", listed,
                                 "an emitter list CSV (required on real hardware)")
        self._generated_text = self.hardware.microscope.scenario.emitter_list_csv()
        return self._own(text_listing(self._generated_text, self.travel_um,
                                      "<simulated field>"))

    def _earlier_candidates_listing(self) -> SurveyListing | None:
        """Return the listing of the candidates an earlier run of this (resumed) region survey
        wrote, with its map; None when there are none (the region is scanned)."""
        earlier = self._earlier_candidates()
        if earlier is None:
            self.emitter_list_used = "the coarse scan's candidates (<stem>_candidates.csv)"
            self.coarse_scan = ("runs after this header (its summary is in the log); "
                                "the background it measures on the map "
                                "replaces Background used")
            return None
        listing = emitter_listing(earlier, self.travel_um)
        with_queue = listing_with_queue(listing, self.resumed_files, self.travel_um)
        listing = self._own(with_queue) if with_queue is not None else listing
        self.emitter_list_used = str(earlier)
        self.candidates_path = earlier
        earlier_map = earlier.with_name(earlier.name.replace("_candidates.csv", "_map.npz"))
        self.map_path = earlier_map if earlier_map.is_file() else None
        return listing

    def _own(self, listing: SurveyListing) -> SurveyListing:
        """Keep ``listing`` as one this procedure made (closed at shutdown); return it."""
        if self._own_listing is not None:
            self._own_listing.close()
        self._own_listing = listing
        return listing

    def calibration_sources(self) -> tuple[Calibration, dict[str, str]]:
        """Return the calibration (FindProcedure.calibration_sources), with the background
        measured on the coarse map once a region has been scanned."""
        cal, sources = super().calibration_sources()
        if self.measured_background_cps is None:
            return cal, sources
        return (dataclasses.replace(cal, background_cps=self.measured_background_cps),
                {**sources, "background": "the coarse map"})

    def _check_scan_cost(self) -> None:
        """Estimate the coarse scan (pixels, time, map size: :attr:`scan_estimate`, one line)
        and refuse it above ``Max scan hours`` (ParameterError naming the region), before any
        hardware is opened; none when this run resumes one whose candidates are there (no
        scan: they are re-used)."""
        assert self.region_um is not None
        previous = str(self.resume_from).strip()
        if previous and _candidates_of(resume_family(previous)) is not None:
            self.scan_estimate = ""
            return
        pixel = (float(self.scan_pixel_x), float(self.scan_pixel_y))
        (ny, nx), seconds, size = scan_cost(*self.region_um, pixel, float(self.scan_dwell))
        self.scan_estimate = (f"region scan of {nx} x {ny} = {nx * ny:,} pixels "
                              f"({pixel[0]:g} x {pixel[1]:g} µm, {float(self.scan_dwell):g} s "
                              f"dwell): estimated {_duration(seconds)}, map {_size(size)}")
        limit = float(self.max_scan_hours)
        if seconds > limit * 3600.0:
            raise ParameterError("region", "Region", str(self.region),
                                 f"a scan of at most {limit:g} h (Max scan hours): this "
                                 f"{self.scan_estimate}; use a coarser pixel, a smaller "
                                 "region or a larger Max scan hours")

    def _check_region(self) -> None:
        """The region's corners (and the scan plane) lie inside the opened stage's travel."""
        assert self.region_um is not None
        if self.travel_um is None:
            return
        lower, upper = self.travel_um
        x0, y0, x1, y1 = self.region_um
        for axis, lo, hi in (("x", x0, x1), ("y", y0, y1)):
            k = "xyz".index(axis)
            if lo < lower[k] or hi > upper[k]:
                raise ParameterError("region", "Region", str(self.region),
                                     f"inside the stage travel ({axis} from {lower[k]:g} to "
                                     f"{upper[k]:g} µm)")
        z = float(self.scan_z)
        if z >= 0 and not lower[2] <= z <= upper[2]:
            raise ParameterError("scan_z", "Scan z", f"{z:g}",
                                 f"inside the stage travel (z from {lower[2]:g} to "
                                 f"{upper[2]:g} µm), or -1 for the stage's z")

    def _earlier_candidates(self) -> Path | None:
        """Return the candidate list an earlier run of this (resumed) survey wrote, if any."""
        return _candidates_of(self.resumed_files)

    def _beside_output(self, suffix: str) -> Path:
        """Return ``<output stem><suffix>`` beside the output (a temporary directory when the
        output is not known)."""
        if self.output_path is not None:
            out = Path(self.output_path)
            return out.with_name(f"{out.stem}{suffix}")
        return Path(tempfile.mkdtemp(prefix="find_survey_")) / suffix.lstrip("_")

    def startup(self) -> None:
        """Prepare (validate, open, read the lists) unless done; write a generated list next
        to the output CSV."""
        super().startup()
        if self._generated_text is not None:
            self.generated_list = self._generated_list_path()
            write_atomic(self.generated_list, self._generated_text)
            self.emitter_list_used = str(self.generated_list)

    def _generated_list_path(self) -> Path:
        """Return ``<output stem>_emitters.csv`` beside the output (a temporary directory
        when the output is not known)."""
        return self._beside_output("_emitters.csv")

    def _discover(self) -> bool:
        """Scan the region and take its candidates as the targets; return False when the scan
        was stopped."""
        assert self.hardware is not None and self.region_um is not None
        self.map_path = self._beside_output("_map.npz")
        self.candidates_path = self.map_path.with_name(
            self.map_path.name.replace("_map.npz", "_candidates.csv"))
        z = float(self.scan_z)
        found = discover(self.hardware.stage, self.hardware.counter, self.calibration(),
                         DiscoverOptions(
                             region_um=self.region_um, z_um=None if z < 0 else z,
                             pixel_um=(float(self.scan_pixel_x), float(self.scan_pixel_y)),
                             dwell_s=float(self.scan_dwell), map_path=self.map_path,
                             candidates_path=self.candidates_path,
                             transit_step_um=float(self.transit_step),
                             max_rate_cps=float(self.max_rate), should_stop=self.should_stop,
                             clock=self.clock()))
        self.discovery = found
        self.coarse_scan = found.summary()
        log.info("SurveyProcedure: %s", found.summary())
        if found.stopped:
            return False
        times = found.listed_times_s
        self.listing = self._own(SurveyListing(
            (dataclasses.replace(t, listed_time_s=times.get(t.name)) for t in found.targets),
            unique_names=True))
        if found.discovery is not None and found.discovery.background_estimated:
            # the background measured on the map replaces the assumed one for the focusing
            assumed = self.calibration().background_cps
            self.measured_background_cps = float(found.discovery.background_cps)
            self._run_parameters = None
            log.info("SurveyProcedure: background %.4g cps measured on the coarse map (was "
                     "%.4g cps)", self.measured_background_cps, assumed)
        self.emitters_total = len(self.listing)
        self.emitter_list_used = str(self.candidates_path)
        return True

    def write_report(self) -> Path | None:
        """Write the HTML report next to the output CSV (with the coarse map and candidates of
        a region survey) and return its path; None without an output CSV."""
        from ..reports.survey_report import default_report_path, write_survey_report

        if self.output_path is None or not Path(self.output_path).is_file():
            return None
        has_map = self.map_path is not None and Path(self.map_path).is_file()
        has_list = self.candidates_path is not None and Path(self.candidates_path).is_file()
        out = default_report_path(self.output_path)
        with atomic_path(out) as tmp:  # whole or not at all (WriteFailed; no partial file)
            try:
                write_survey_report(self.output_path, out_path=tmp,
                                    map_path=self.map_path if has_map else None,
                                    candidates_path=self.candidates_path if has_list else None)
            except ValueError as exc:  # the report's own write failed: raise its OSError
                cause = exc.__context__
                if isinstance(cause, OSError) and "cannot write the report" in str(exc):
                    raise cause from None
                raise
        return out

    def execute(self) -> None:
        """Copy the resumed rows, then run survey.survey() on the remaining emitters."""
        assert self.hardware is not None
        if self.region_um is not None and self.listing is None:
            if not self._discover():
                self.summary_text = f"survey stopped during the coarse scan ({self.coarse_scan})"
                self._safe_um = self.hardware.stage.target_um()
                return
        listing = self.listing
        assert listing is not None
        total = max(len(listing), 1)
        done = 0
        for row in listing.resumed_rows():  # one per name; their names are marked surveyed
            self.emit("results", row)
            done += 1
        self.emit("progress", min(100.0, 100.0 * done / total))

        def on_emitter(row: dict) -> None:
            nonlocal done
            done += 1
            self.emit("results", row)  # (the listing grows by the neighbours queued)
            self.emit("progress", min(100.0, 100.0 * done / max(len(listing), total)))

        try:
            outcome = survey(self.hardware.stage, self.hardware.counter, self.calibration(),
                             listing, self.run_parameters(), self._options(on_emitter))
        except HARDWARE_FAULTS:
            self.summary_text = (f"survey stopped by a hardware fault: {done} of "
                                 f"{len(listing)} emitters done")
            raise
        self.outcome = outcome
        self.summary_text = outcome.summary()
        # the stage is left at the last emitter's focus (inside travel, halted)
        self._safe_um = self.hardware.stage.target_um()
        self._completed = True
        log.info("SurveyProcedure: %s", self.summary_text)

    def _options(self, on_row) -> SurveyOptions:
        """The survey's options from the parameters (rows to ``on_row``, not kept)."""
        return SurveyOptions(
            max_iterations=int(self.max_iterations), bounding_box_um=float(self.box_half_size),
            transit_step_um=float(self.transit_step), max_rate_cps=float(self.max_rate),
            trace_periods=int(self.trace_periods), follow_drift=bool(self.follow_drift),
            reference_interval_s=(float(self.reference_interval)
                                  if self.reference_interval > 0 else None),
            search=bool(self.search), queue_beside=self.region_um is not None,
            on_queued=self._queue_file().write if self.region_um is not None else None,
            search_budget=int(self.search_budget) if self.search_budget > 0 else None,
            should_stop=self.should_stop, on_row=on_row, keep_rows=False, clock=self.clock())

    @property
    def queue_written(self) -> Path | None:
        """Get the queue file this run wrote neighbours to (None: it queued none)."""
        return self._queue.path if self._queue is not None and self._queue.written else None

    def _queue_file(self) -> QueueFile:
        """The queue file beside the output (``<stem>_queued.csv``: what a resume reads)."""
        self._queue = self._queue or QueueFile(self._beside_output(QUEUE_SUFFIX))
        return self._queue

    def shutdown(self) -> None:
        """Halt, go back unless completed and close the hardware (FindProcedure.shutdown);
        remove the listing this procedure made (a list file's stays for its later reads)."""
        try:
            super().shutdown()
        finally:
            if self._queue is not None:
                self._queue.close()
            if self._own_listing is not None:
                self._own_listing.close()


def _candidates_of(files: list[Path]) -> Path | None:
    """The first ``<stem>_candidates.csv`` beside ``files`` (a resume's family) that exists."""
    found = (p.with_name(f"{p.stem}_candidates.csv") for p in files)
    return next((c for c in found if c.is_file()), None)
