"""What a resumed survey copies: the rows of an earlier (interrupted) survey CSV and of its
numbered siblings (``k.csv``, ``k_1.csv``, ``k_2.csv``: what earlier resumes of it wrote), read
line by line."""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from pathlib import Path

from ..loops import columns as C
from ..loops.survey_csv import iter_survey_rows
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
    from all the work done, whichever file holds it. (A resumed survey streams
    :func:`iter_resume_rows` into its listing instead: one row per name is kept there.)
    """
    rows: list[dict] = []
    seen: set[str] = set()
    for row in iter_resume_rows(paths):
        if row[C.NAME] not in seen:
            seen.add(row[C.NAME])
            rows.append(row)
    return rows


def iter_resume_rows(paths: list[Path]) -> Iterator[dict]:
    """Yield the complete survey rows of ``paths`` in order, read line by line (a name may
    come again: its first row counts); ParameterError when the first path is no survey CSV,
    a warning for a sibling that is not one (its rows read so far count)."""
    for k, path in enumerate(paths):
        try:
            yield from iter_survey_rows(path)
        except (OSError, ValueError, UnicodeError) as exc:
            if k == 0:
                raise ParameterError("resume_from", "Resume from", str(path),
                                     f"a survey CSV ({exc})") from None
            log.warning("not resuming from %s: %s", path, exc)
