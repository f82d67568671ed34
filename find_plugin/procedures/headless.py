"""Headless runs of the FiND procedures: Results + Worker and a text progress bar.

``run_headless(procedure, output)`` writes a PyMeasure Results CSV (a fresh file: PyMeasure
silently reloads an existing one instead of writing) and waits for the Worker by polling (a bare
``Worker.join()`` aborts the run). The command line (:mod:`find_plugin.cli`) and the soak
benchmark run procedures through it.
"""

from __future__ import annotations

import logging
import queue
import sys
import time
from pathlib import Path
from typing import TextIO

from pymeasure.experiment import Procedure, Results, Worker, unique_filename

log = logging.getLogger(__name__)

_PREFIX = {"FocusProcedure": "focus_", "TrackProcedure": "track_",
           "SurveyProcedure": "survey_"}


class HeadlessRunError(RuntimeError):
    """A headless run failed or was aborted; ``path`` is the (valid) CSV written so far."""

    def __init__(self, message: str, path: Path, status: int) -> None:
        super().__init__(message)
        self.path = path
        self.status = status


def fresh_output_path(output: str | Path, procedure: Procedure | None = None) -> Path:
    """Return a CSV path that does not exist yet.

    A directory (existing, or given with a trailing separator) gets a unique name from
    PyMeasure's ``unique_filename``; an existing file gets ``<stem>_<n><suffix>`` beside it.
    """
    text = str(output)
    path = Path(output)
    if path.is_dir() or text.endswith(("/", "\\")):
        path.mkdir(parents=True, exist_ok=True)
        prefix = _PREFIX.get(type(procedure).__name__, "find_") if procedure else "find_"
        return Path(unique_filename(str(path), prefix=prefix))
    path.parent.mkdir(parents=True, exist_ok=True)
    if not path.suffix:
        path = path.with_suffix(".csv")
    if not path.exists():
        return path
    n = 1
    while True:
        candidate = path.with_name(f"{path.stem}_{n}{path.suffix}")
        if not candidate.exists():
            return candidate
        n += 1


def _bar(fraction: float, width: int = 30) -> str:
    filled = int(round(max(0.0, min(1.0, fraction)) * width))
    return "[" + "#" * filled + "-" * (width - filled) + f"] {100 * fraction:5.1f} %"


def run_headless(procedure: Procedure, output: str | Path, progress: bool = True,
                 stream: TextIO | None = None, timeout_s: float | None = None,
                 stop_after_s: float | None = None) -> Path:
    """Run ``procedure`` in a PyMeasure Worker, writing a fresh CSV under ``output``.

    Prints a progress bar on stderr (``progress``) and returns the CSV path. Raises
    HeadlessRunError if the run FAILED or was ABORTED (the CSV stays valid). ``timeout_s``
    aborts a run that takes longer (wall clock); ``stop_after_s`` requests a clean stop after
    that many wall-clock seconds (like the window's Abort). Ctrl-C stops the run cleanly.
    """
    stream = stream if stream is not None else sys.stderr
    path = fresh_output_path(output, procedure)
    procedure.output_path = path
    results = Results(procedure, str(path))
    worker = Worker(results)
    t0 = time.monotonic()
    last_fraction, last_print = 0.0, 0.0
    worker.start()
    try:
        while worker.is_alive():
            try:
                item = worker.monitor_queue.get(timeout=0.05)
            except queue.Empty:
                item = ("tick", None)
            if item is None:
                continue
            topic, record = item
            if topic == "progress":
                last_fraction = float(record) / 100.0
            elapsed = time.monotonic() - t0
            if progress and elapsed - last_print >= 0.2:
                stream.write("\r" + _bar(last_fraction) + f"  {elapsed:6.1f} s")
                stream.flush()
                last_print = elapsed
            if timeout_s is not None and elapsed > timeout_s:
                log.warning("headless run exceeded %s s; aborting", timeout_s)
                worker.stop()
            if stop_after_s is not None and elapsed > stop_after_s:
                worker.stop()
    except KeyboardInterrupt:
        stream.write("\ninterrupted: stopping the run cleanly ...\n")
        worker.stop()
        while worker.is_alive():
            worker.join(timeout=0.5)
    worker.join(timeout=5.0)  # already finished: returns at once (never a bare join())
    if progress:
        stream.write("\r" + _bar(1.0 if procedure.status == Procedure.FINISHED
                                 else last_fraction) + "\n")
        stream.flush()
    status = procedure.status
    if status != Procedure.FINISHED:
        label = Procedure.STATUS_STRINGS.get(status, str(status)) if hasattr(
            Procedure, "STATUS_STRINGS") else str(status)
        raise HeadlessRunError(f"run {label.lower()}; data so far in {path}", path, status)
    return path
