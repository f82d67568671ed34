"""What a survey gives back: its tallies, the reference emitter's checks and the one-line
summary (:class:`SurveyOutcome`), the rows themselves only when asked to keep them. Positions
in µm, times in s.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field

import numpy as np

from . import columns as C
from .outcome import Status, describe_t_focus
from .survey_state import DriftFollower


@dataclass(frozen=True)
class ReferenceCheck:
    """One re-focus of the reference emitter: when (s from the survey start; the time its final
    position refers to), where it was focused (µm), its outcome and what the drift tracker made
    of it."""

    time_s: float
    name: str
    final_um: np.ndarray
    outcome: str
    update: str


@dataclass
class SurveyOutcome:
    """Summary of a :func:`survey` run.

    ``rows``: every row made, in order, only when the options keep them (``keep_rows``;
    without, the rows went only to ``on_row``); the summary's figures are tallied as the rows
    are made (:meth:`add`): the rows made, per outcome, how many needed a search, and each
    focused row's t_focus (16 bytes per focused row)."""

    rows: list[dict] = field(default_factory=list)
    skipped: int = 0
    stopped: bool = False
    error: str = ""  # the hardware fault that ended the survey ("" if none)
    reference_checks: list[ReferenceCheck] = field(default_factory=list)
    drift: DriftFollower | None = field(default=None, repr=False)
    keep_rows: bool = True
    n_rows: int = 0  # the rows made (kept or not)
    searched: int = 0  # the rows whose emitter needed a search
    _counts: dict[str, int] = field(default_factory=dict, repr=False)
    #: the focused rows' t_focus in measurements and in s
    _t_focus: array = field(default_factory=lambda: array("d"), repr=False)
    _t_focus_s: array = field(default_factory=lambda: array("d"), repr=False)

    def add(self, row: dict) -> None:
        """Tally one row (and keep it with ``keep_rows``)."""
        if self.keep_rows:
            self.rows.append(row)
        self.n_rows += 1
        self._counts[row[C.OUTCOME]] = self._counts.get(row[C.OUTCOME], 0) + 1
        if row.get(C.SEARCH_MEASUREMENTS, 0) > 0:
            self.searched += 1
        if row[C.OUTCOME] == Status.FOCUSED and row.get(C.T_FOCUS_MEASUREMENTS, -1) >= 0:
            self._t_focus.append(row[C.T_FOCUS_MEASUREMENTS])
            self._t_focus_s.append(row.get(C.T_FOCUS_S, math.nan))

    @property
    def counts(self) -> dict[str, int]:
        """Get the number of rows per outcome."""
        return dict(self._counts)

    def summary(self) -> str:
        """Return a one-line human summary."""
        parts = ", ".join(f"{n} {k}" for k, n in sorted(self.counts.items()))
        return (f"survey of {self.n_rows} emitter{'' if self.n_rows == 1 else 's'}"
                f"{self._ending()}: {parts or 'none'}"
                f"{self._extra()}")

    def _ending(self) -> str:
        """How the survey ended, for the summary ("" when it ran to the end of its list)."""
        if self.error:
            return f" (stopped by a hardware fault: {self.error})"
        return " (stopped)" if self.stopped else ""

    def _extra(self) -> str:
        """The summary's tail: emitters done before, searched, and the focused emitters'
        median t_focus (measurements and s)."""
        extra = f", {self.skipped} already done" if self.skipped else ""
        if self.searched:
            extra += f", {self.searched} needed a search"
        if self._t_focus:
            extra += "; median t_focus " + describe_t_focus(
                np.median(np.asarray(self._t_focus)), np.median(np.asarray(self._t_focus_s)))
        return extra
