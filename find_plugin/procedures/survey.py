"""SurveyProcedure: focus on every emitter of a list, one summary row each, resumable.

``Emitter list`` "" on the simulator generates the "field" scenario's coarse list and writes it
next to the output CSV (``<output stem>_emitters.csv``). ``Resume from`` names an earlier
(interrupted) survey CSV: its complete rows, and those of its numbered siblings
(``k.csv``, ``k_1.csv``, ``k_2.csv``: what earlier resumes of it wrote), are copied first into
this run's CSV and those emitters are skipped, so the new file holds exactly one row per
emitter. Every listed position is checked against the opened stage's travel in ``prepare()``,
before the CSV is made.
"""

from __future__ import annotations

import logging
import re
import tempfile
from pathlib import Path

from pymeasure.experiment import (
    FloatParameter,
    IntegerParameter,
    ListParameter,
    Metadata,
    Parameter,
)

from ..loops import columns as C
from ..loops.emitters import EmitterTarget, parse_emitter_list, read_emitter_list
from ..loops.survey import HARDWARE_FAULTS, read_survey_rows, survey
from .base import SCENARIOS, FindProcedure
from .validation import ParameterError

log = logging.getLogger(__name__)


def resume_family(path: str | Path) -> list[Path]:
    """Return ``path`` and its numbered siblings ``<stem>_<n><suffix>`` (the files earlier
    resumes of the same output wrote), in order of ``n``."""
    path = Path(path)
    pattern = re.compile(re.escape(path.stem) + r"_(\d+)" + re.escape(path.suffix))
    try:
        entries = list(path.parent.iterdir())
    except OSError:
        entries = []
    numbered = sorted((int(m.group(1)), p) for p in entries
                      if (m := pattern.fullmatch(p.name)) and p.is_file())
    return [path] + [p for _, p in numbered]


def read_resume_rows(paths: list[Path]) -> list[dict]:
    """Return the complete survey rows of ``paths``, one per emitter name (the first seen).

    The first path must be a survey CSV (ValueError otherwise); a sibling that is not one is
    skipped with a warning. So a survey killed twice and rerun on the same output continues
    from all the work done, whichever file holds it.
    """
    rows: list[dict] = []
    seen: set[str] = set()
    for k, path in enumerate(paths):
        try:
            found = read_survey_rows(path)
        except (OSError, ValueError, UnicodeError) as exc:
            if k == 0:
                raise ParameterError("resume_from", "Resume from", str(path),
                                     f"a survey CSV ({exc})") from None
            log.warning("not resuming from %s: %s", path, exc)
            continue
        for row in found:
            if row[C.NAME] not in seen:
                seen.add(row[C.NAME])
                rows.append(row)
    return rows


class SurveyProcedure(FindProcedure):
    """Survey a list of emitters with fixed FiND parameters (paper Fig. 4)."""

    scenario = ListParameter("Scenario", choices=SCENARIOS, default="field")
    emitter_file = Parameter("Emitter list", default="",
                             description="CSV name,x_um,y_um,z_um; empty = simulated field")
    resume_from = Parameter("Resume from", default="",
                            description="an interrupted survey CSV to complete")
    snr = FloatParameter("SNR", default=0.0, minimum=0.0, maximum=1e6,
                         description="assumed SNR per dwell (0: from the counts; the paper's "
                                     "FiND-6 survey chose the low end, 10)")
    dwell = FloatParameter("Dwell", units="s", default=10e-3, minimum=1e-5, maximum=10.0)
    max_iterations = IntegerParameter("Max iterations", default=30, minimum=1, maximum=100000)
    trace_periods = IntegerParameter("Trace periods", default=100, minimum=0, maximum=1000000)
    transit_step = FloatParameter("Transit step", units="um", default=10.0, minimum=0.01,
                                  maximum=100.0)

    emitter_list_used = Metadata("Emitter list used", default="unknown")
    emitters_total = Metadata("Emitters", default=0)
    emitters_done_before = Metadata("Emitters already done", default=0)

    DATA_COLUMNS = list(C.SURVEY_COLUMNS)

    def __init__(self, **kwargs) -> None:
        super().__init__(**kwargs)
        self.targets: list[EmitterTarget] = []
        self.previous_rows: list[dict] = []
        self.generated_list: Path | None = None
        self.resumed_files: list[Path] = []
        self._generated_text: str | None = None
        self.summary_text = "survey not run"

    def _validate_more(self) -> None:
        """The emitter list (when given) reads cleanly; "Resume from" is a survey CSV."""
        listed = str(self.emitter_file).strip()
        if listed:
            parse_check = read_emitter_list(listed)  # EmitterListError: line and field
            if not parse_check:  # pragma: no cover - read_emitter_list refuses empty lists
                raise ParameterError("emitter_file", "Emitter list", listed, "a non-empty list")
        elif str(self.stage_address).strip().lower() != "simulated":
            raise ParameterError("emitter_file", "Emitter list", listed,
                                 "an emitter list CSV (required on real hardware)")
        previous = str(self.resume_from).strip()
        if previous:
            path = Path(previous)
            if not path.is_file():
                raise ParameterError("resume_from", "Resume from", previous,
                                     "an existing survey CSV (no such file)")
            try:
                read_survey_rows(path)
            except (ValueError, UnicodeError) as exc:
                raise ParameterError("resume_from", "Resume from", previous,
                                     f"a survey CSV ({exc})") from None

    def _prepare_more(self) -> None:
        """Read the rows to resume (the named CSV and its numbered siblings) and the emitter
        list (or the simulated field's), every position checked against the opened stage's
        travel: EmitterListError naming the line and field, before any file is made."""
        assert self.hardware is not None
        previous = str(self.resume_from).strip()
        self.resumed_files = resume_family(previous) if previous else []
        self.previous_rows = read_resume_rows(self.resumed_files)
        listed = str(self.emitter_file).strip()
        if listed:
            self.targets = read_emitter_list(listed, self.travel_um)
            self.emitter_list_used = listed
        else:
            if self.hardware.microscope is None:
                raise ParameterError("emitter_file", "Emitter list", listed,
                                     "an emitter list CSV (required on real hardware)")
            self._generated_text = self.hardware.microscope.scenario.emitter_list_csv()
            self.targets = parse_emitter_list(self._generated_text, self.travel_um,
                                              "<simulated field>")
        names = {t.name for t in self.targets}
        self.previous_rows = [r for r in self.previous_rows if r[C.NAME] in names]
        self.emitters_total = len(self.targets)
        self.emitters_done_before = len(self.previous_rows)

    def startup(self) -> None:
        """Prepare (validate, open, read the lists) unless done; write a generated list next
        to the output CSV."""
        super().startup()
        if self._generated_text is not None:
            self.generated_list = self._generated_list_path()
            self.generated_list.write_text(self._generated_text, encoding="utf-8")
            self.emitter_list_used = str(self.generated_list)

    def _generated_list_path(self) -> Path:
        """Return ``<output stem>_emitters.csv`` beside the output (a temporary directory
        when the output is not known)."""
        if self.output_path is not None:
            out = Path(self.output_path)
            return out.with_name(f"{out.stem}_emitters.csv")
        return Path(tempfile.mkdtemp(prefix="find_survey_")) / "emitters.csv"

    def execute(self) -> None:
        """Copy the resumed rows, then run survey.survey() on the remaining emitters."""
        assert self.hardware is not None
        total = max(len(self.targets), 1)
        done = 0
        seen: set[str] = set()
        for row in self.previous_rows:
            if row[C.NAME] in seen:
                continue
            seen.add(row[C.NAME])
            self.emit("results", row)
            done += 1
        self.emit("progress", 100.0 * done / total)

        def on_emitter(row: dict) -> None:
            nonlocal done
            done += 1
            self.emit("results", row)
            self.emit("progress", float(100.0 * done / total))

        try:
            outcome = survey(self.hardware.stage, self.hardware.counter, self.calibration(),
                             self.targets, parameters=self.run_parameters(),
                             max_iterations=int(self.max_iterations),
                             bounding_box_um=float(self.box_half_size),
                             transit_step_um=float(self.transit_step),
                             max_rate_cps=float(self.max_rate),
                             trace_periods=int(self.trace_periods), done_names=seen,
                             should_stop=self.should_stop, on_emitter=on_emitter,
                             clock=self.clock())
        except HARDWARE_FAULTS:
            self.summary_text = (f"survey stopped by a hardware fault: {done} of "
                                 f"{len(self.targets)} emitters done")
            raise
        self.outcome = outcome
        self.summary_text = outcome.summary()
        # the stage is left at the last emitter's focus (inside travel, halted)
        self._safe_um = self.hardware.stage.target_um()
        self._completed = True
        log.info("SurveyProcedure: %s", self.summary_text)
