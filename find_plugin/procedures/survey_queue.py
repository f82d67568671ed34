"""A region survey's queue on disk: the neighbours its shape test located beside candidates and
queued (:mod:`find_plugin.loops.survey_beside`), written to ``<output stem>_queued.csv`` as
they are queued, so that a resumed survey surveys those it had not reached.

The file is an emitter list (``name,x_um,y_um,z_um``, positions in the candidates' frame, µm),
created with its header when the first neighbour is queued; each line is flushed on its own,
before the row of the candidate that found it reaches the output CSV. A resumed survey reads
the queues of every file it resumes (``k_queued.csv``, ``k_1_queued.csv``, ...: the output and
its numbered siblings) after the candidates; a name queued twice counts once.
"""

from __future__ import annotations

import csv
import io
import itertools
import logging
from collections.abc import Iterable, Iterator
from pathlib import Path

from ..io.checked import RowFile, write_atomic
from ..loops.emitter_listing import text_listing
from ..loops.emitters import EmitterListError, EmitterTarget
from ..loops.survey_listing import SurveyListing
from .validation import ParameterError

log = logging.getLogger(__name__)

#: The queue's file name after the output's stem.
QUEUE_SUFFIX = "_queued.csv"
#: Its header line.
HEADER = "name,x_um,y_um,z_um"


def queue_path(output: str | Path) -> Path:
    """The queue file beside the survey CSV ``output``."""
    out = Path(output)
    return out.with_name(f"{out.stem}{QUEUE_SUFFIX}")


class QueueFile:
    """Write queued targets to ``path`` (made with its header at the first; appended to when
    there already, as a rerun of the same output is)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._rows: RowFile | None = None

    def write(self, target: EmitterTarget) -> None:
        """Append ``target`` (its name and listed position, µm) and flush it; WriteFailed
        when it cannot be."""
        if self._rows is None:
            if not self.path.is_file():
                write_atomic(self.path, HEADER + "\n")
            self._rows = RowFile(self.path)
        line = io.StringIO()
        csv.writer(line, lineterminator="").writerow(
            [target.name, *(f"{float(v):.6f}" for v in target.position_um)])
        self._rows.write_row(line.getvalue())

    @property
    def written(self) -> bool:
        """Get whether a target has been written (the file is there)."""
        return self._rows is not None and bool(self._rows.rows)

    def close(self) -> None:
        """Close the file (nothing when none was written)."""
        if self._rows is not None:
            self._rows.close()


def earlier_queues(resumed_files: Iterable[Path]) -> list[Path]:
    """The queue files beside the survey CSVs a resume copies (those that exist)."""
    return [q for q in map(queue_path, resumed_files) if q.is_file()]


def queued_targets(paths: Iterable[Path], limits_um=None) -> Iterator[EmitterTarget]:
    """Yield the targets of the queue files ``paths`` in order, each name once; a position
    outside ``limits_um`` or a malformed line raises EmitterListError naming the file and
    line."""
    seen: set[str] = set()
    for path in paths:
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeError) as exc:
            raise EmitterListError(str(path), 0, "file", f"cannot be read ({exc})") from None
        listing = text_listing(text, limits_um, str(path))
        try:
            for target in listing.targets():
                if target.name not in seen:
                    seen.add(target.name)
                    yield target
        finally:
            listing.close()


def listing_with_queue(listing: SurveyListing, resumed_files: list[Path],
                       limits_um=None) -> SurveyListing | None:
    """A new listing (the caller closes it) of ``listing``'s targets followed by the targets
    the queue files beside ``resumed_files`` hold and ``listing`` does not; None when there
    are none. A queue file that cannot be read raises ParameterError (``Resume from``) naming
    its line."""
    try:
        queued = [t for t in queued_targets(earlier_queues(resumed_files), limits_um)
                  if t.name not in listing]
    except EmitterListError as exc:
        raise ParameterError("resume_from", "Resume from", str(resumed_files[0]),
                             f"a survey whose queue of neighbours can be read ({exc}); mend "
                             "the queue file, or remove it (its neighbours are then not "
                             "surveyed)") from None
    if not queued:
        return None
    log.info("SurveyProcedure: %d queued neighbours of the earlier run listed after its "
             "candidates", len(queued))
    return SurveyListing(itertools.chain(listing.targets(), queued), unique_names=True)
