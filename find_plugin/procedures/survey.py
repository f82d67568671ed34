"""SurveyProcedure: focus on every emitter of a list, one summary row each, resumable.

``Emitter list`` "" on the simulator generates the "field" scenario's coarse list and writes it
next to the output CSV (``<output stem>_emitters.csv``). ``Resume from`` names an earlier
(interrupted) survey CSV: its complete rows are copied first into this run's CSV and those
emitters are skipped, so the new file holds exactly one row per emitter.
"""

from __future__ import annotations

import logging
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
from ..loops.survey import read_survey_rows, survey
from .base import SCENARIOS, FindProcedure
from .validation import ParameterError

log = logging.getLogger(__name__)


class SurveyProcedure(FindProcedure):
    """Survey a list of emitters with fixed FiND parameters (paper Fig. 4)."""

    scenario = ListParameter("Scenario", choices=SCENARIOS, default="field")
    emitter_file = Parameter("Emitter list", default="",
                             description="CSV name,x_um,y_um,z_um; empty = simulated field")
    resume_from = Parameter("Resume from", default="",
                            description="an interrupted survey CSV to complete")
    snr = FloatParameter("SNR", default=10.0, minimum=0.0, maximum=1e6,
                         description="SNR the auto FiND parameters are chosen for (low end)")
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

    def startup(self) -> None:
        """Validate, read (or generate) the emitter list and the rows to resume, then open
        hardware."""
        self.validate()  # before the resumed file is read and before any hardware is opened
        previous = str(self.resume_from).strip()
        self.previous_rows = read_survey_rows(previous) if previous else []
        super().startup()
        lower, upper = self.hardware.stage.limits_um()
        listed = str(self.emitter_file).strip()
        if listed:
            self.targets = read_emitter_list(listed, (lower, upper))
            self.emitter_list_used = listed
        else:
            if self.hardware.microscope is None:
                raise ValueError("Emitter list is required on real hardware (got '')")
            text = self.hardware.microscope.scenario.emitter_list_csv()
            self.generated_list = self._generated_list_path()
            self.generated_list.write_text(text, encoding="utf-8")
            self.targets = parse_emitter_list(text, (lower, upper), str(self.generated_list))
            self.emitter_list_used = str(self.generated_list)
        names = {t.name for t in self.targets}
        self.previous_rows = [r for r in self.previous_rows if r[C.NAME] in names]
        self.emitters_total = len(self.targets)
        self.emitters_done_before = len(self.previous_rows)

    def _generated_list_path(self) -> Path:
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

        outcome = survey(self.hardware.stage, self.hardware.counter, self.calibration(),
                         self.targets, parameters=self.run_parameters(),
                         max_iterations=int(self.max_iterations),
                         bounding_box_um=float(self.box_half_size),
                         transit_step_um=float(self.transit_step),
                         max_rate_cps=float(self.max_rate),
                         trace_periods=int(self.trace_periods), done_names=seen,
                         should_stop=self.should_stop, on_emitter=on_emitter,
                         clock=self.clock())
        self.outcome = outcome
        self.summary_text = outcome.summary()
        # the stage is left at the last emitter's focus (inside travel, halted)
        self._safe_um = self.hardware.stage.target_um()
        self._completed = True
        log.info("SurveyProcedure: %s", self.summary_text)
