"""What a user sees when something goes wrong: one line with the cause and what to try.

:func:`explain` is the one place that turns an exception into that line and the process exit
code (:data:`EXIT_CODES`); the traceback goes only to the log file (``--log-file``) or, with
``--verbose``, to stderr. :func:`configure_logging` sets up the console (warnings from
find-plugin as one line each, no tracebacks unless ``--verbose``) and the optional log file.
"""

from __future__ import annotations

import logging
import sys
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_BAD_INPUT = 2
EXIT_HARDWARE_FAULT = 3
EXIT_INTERRUPTED = 130

#: The documented exit codes (README "Exit codes").
EXIT_CODES = {
    EXIT_OK: "the run completed (whatever the emitter's outcome)",
    EXIT_INTERNAL: "an unexpected error (a bug): rerun with --verbose and report it",
    EXIT_BAD_INPUT: "bad input (a value, an emitter list, --output) or a device that cannot be "
                    "opened; nothing was written",
    EXIT_HARDWARE_FAULT: "a hardware fault, or a failed write (a full disk), during the run; the "
                         "CSV holds the rows so far",
    EXIT_INTERRUPTED: "interrupted (Ctrl-C, SIGTERM or SIGHUP): stopped cleanly, stage halted",
}

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Problem:
    """An exception as the user sees it: the exit ``code`` and one ``line`` (no newline)."""

    code: int
    line: str


def one_line(text: object) -> str:
    """Return ``text`` with every run of whitespace (newlines too) as one space."""
    return " ".join(str(text).split())


def _flag(parameter: str, flags: Mapping[str, str], label: str) -> str:
    return flags.get(parameter) or f"{label} ({parameter})"


def hardware_fault_text(exc: BaseException) -> str:
    """Return the cause of a hardware fault in one line (device, call, what failed)."""
    from ..loops.recovery import InstrumentFault  # the loops only once something failed

    if isinstance(exc, InstrumentFault):
        text = f"the {exc.device} failed during {exc.operation}: {one_line(exc.first_error)}"
        if exc.final_error is not None:
            text += f"; the recovery failed too: {one_line(exc.final_error)}"
        return text
    return one_line(exc) or type(exc).__name__


def is_hardware_fault(exc: BaseException | None) -> bool:
    """Return whether ``exc`` is a fault of the hardware or its link (not bad input, no bug)."""
    from ..instruments.errors import InstrumentError
    from ..loops.recovery import InstrumentFault
    from ..loops.safety import MotionRefused

    return isinstance(exc, (InstrumentFault, InstrumentError, MotionRefused, ConnectionError,
                            OSError))


def explain(exc: BaseException, flags: Mapping[str, str] | None = None,
            resume_hint: str = "") -> Problem:
    """Return the exit code and the one line for ``exc``.

    ``flags`` maps procedure parameter names to command-line flags (``box_half_size`` ->
    ``--box``) so that messages name what the user typed; ``resume_hint`` is added to a
    hardware fault's line (e.g. how to resume a survey).
    """
    from ..hardware import HardwareError, OpenError
    from ..instruments.errors import OpenFailed
    from ..io.checked import WriteFailed
    from ..io.output_lock import OutputBusy
    from ..loops.emitters import EmitterListError
    from ..procedures.headless import HeadlessRunError, OutputError
    from ..procedures.validation import ParameterError

    flags = flags or {}
    if isinstance(exc, WriteFailed):
        return Problem(EXIT_HARDWARE_FAULT, one_line(exc.line()))
    if isinstance(exc, OutputBusy):
        return Problem(EXIT_BAD_INPUT, one_line(f"{flags.get('output', 'output')} {exc}"))
    if isinstance(exc, HeadlessRunError):
        return _explain_run(exc, flags, resume_hint)
    if isinstance(exc, KeyboardInterrupt):
        return Problem(EXIT_INTERRUPTED, f"interrupted ({one_line(exc) or 'SIGINT'})")
    if isinstance(exc, ParameterError):
        flag = _flag(exc.parameter, flags, exc.label)
        return Problem(EXIT_BAD_INPUT, one_line(f"{flag} = {exc.value!r}: must be {exc.allowed}"))
    if isinstance(exc, EmitterListError):
        return Problem(EXIT_BAD_INPUT, one_line(f"{flags.get('emitter_file', 'emitter list')} "
                                                f"{exc}"))
    if isinstance(exc, OpenError):
        flag = flags.get(f"{exc.role}_address", exc.role)
        where = flag if exc.address in exc.cause else f"{flag} {exc.address}"
        hint = f"; {exc.hint}" if exc.hint else ""
        return Problem(EXIT_BAD_INPUT, one_line(f"{where}: {exc.cause}{hint}"))
    if isinstance(exc, OutputError):
        return Problem(EXIT_BAD_INPUT, one_line(f"{flags.get('output', 'output')} {exc}"))
    if isinstance(exc, (HardwareError, OpenFailed, ValueError)):
        return Problem(EXIT_BAD_INPUT, one_line(exc))
    if is_hardware_fault(exc):
        return Problem(EXIT_HARDWARE_FAULT, f"hardware fault: {hardware_fault_text(exc)}")
    return Problem(EXIT_INTERNAL, one_line(
        f"internal error: {type(exc).__name__}: {exc}; rerun with --verbose for the traceback "
        "and please report it"))


def _explain_run(exc, flags: Mapping[str, str], resume_hint: str) -> Problem:
    """A run that started (its CSV exists) but did not finish."""
    where = f"data so far in {exc.path}"
    if exc.signal_name is not None:
        return Problem(EXIT_INTERRUPTED, f"interrupted by {exc.signal_name}: the run stopped "
                                         f"cleanly (stage halted); {where}")
    cause = exc.cause
    if cause is None:
        return Problem(EXIT_INTERNAL, f"run aborted; {where}")
    from ..io.checked import WriteFailed

    if isinstance(cause, WriteFailed):  # the disk, not the hardware: say which file, what is in it
        hint = f"; {resume_hint}" if resume_hint else ""
        return Problem(EXIT_HARDWARE_FAULT, one_line(f"the run stopped: {cause.line()}{hint}"))
    if is_hardware_fault(cause):
        hint = f"; {resume_hint}" if resume_hint else ""
        return Problem(EXIT_HARDWARE_FAULT, one_line(
            f"hardware fault during the run: {hardware_fault_text(cause)}; {where}{hint}"))
    inner = explain(cause, flags)
    if inner.code == EXIT_BAD_INPUT:
        return Problem(EXIT_BAD_INPUT, f"{inner.line}; {where}")
    return Problem(EXIT_INTERNAL, one_line(
        f"run failed: {type(cause).__name__}: {cause}; {where}; rerun with --verbose for the "
        "traceback"))


def report(exc: BaseException, flags: Mapping[str, str] | None = None, resume_hint: str = "",
           stream: TextIO | None = None, verbose: bool = False) -> int:
    """Print ``error: <line>`` for ``exc`` (the traceback first with ``verbose``), log it with
    its traceback (to the log file, not the console), and return the exit code."""
    stream = stream if stream is not None else sys.stderr
    problem = explain(exc, flags, resume_hint)
    causes = [exc]
    if isinstance(getattr(exc, "cause", None), BaseException):  # a failed run's own error
        causes.append(exc.cause)
    if verbose and problem.code != EXIT_INTERRUPTED:
        for item in causes:
            if item.__traceback__ is not None:
                traceback.print_exception(type(item), item, item.__traceback__, file=stream)
    _log.error("%s", problem.line, exc_info=causes[-1], extra={"console": False})
    stream.write(f"error: {problem.line}\n")
    stream.flush()
    return problem.code


# -- logging ------------------------------------------------------------------------------------
class OneLineFormatter(logging.Formatter):
    """``warning: <message>`` with the exception (if any) as a short tail, never a traceback."""

    def format(self, record: logging.LogRecord) -> str:
        text = one_line(record.getMessage())
        if record.exc_info and record.exc_info[1] is not None:
            cause = one_line(record.exc_info[1])
            if cause and cause not in text:
                text += f" ({cause})"
        return f"{record.levelname.lower()}: {text}"


def _console_filter(verbose: bool) -> Callable[[logging.LogRecord], bool]:
    """Verbose: every record. Otherwise find-plugin's warnings only (a recovery, a re-opened
    link): errors are summed up by the command's own last line (and logged in full to the log
    file), so that a lost link is one line, not a page of tracebacks."""
    def keep(record: logging.LogRecord) -> bool:
        if not getattr(record, "console", True):
            return False
        return verbose or (record.name.startswith("find_plugin")
                           and record.levelno < logging.ERROR)
    return keep


class _QuietFileHandler(logging.FileHandler):
    """A log file whose failed write (a full disk) is one warning line on stderr, once, instead
    of logging's "--- Logging error ---" traceback for every record."""

    _warned = False

    def handleError(self, record: logging.LogRecord) -> None:  # noqa: N802 - logging's name
        if not self._warned:
            self._warned = True
            exc = sys.exc_info()[1]
            sys.stderr.write(f"warning: cannot write the log file {self.baseFilename} "
                             f"({one_line(exc)}); logging to it stopped\n")


def configure_logging(verbose: bool = False, log_file: str | Path | None = None,
                      stream: TextIO | None = None) -> Callable[[], None]:
    """Log find-plugin's warnings to ``stream`` (stderr) one line each, errors not (the command
    reports the error that ended it in one line; ``verbose``: INFO and
    up from every library, with tracebacks), and everything from INFO up with tracebacks to
    ``log_file`` (appended to; OSError when it cannot be opened). Returns a function that
    undoes this."""
    root = logging.getLogger()
    console = logging.StreamHandler(stream if stream is not None else sys.stderr)
    console.addFilter(_console_filter(verbose))
    if verbose:
        console.setLevel(logging.INFO)
        console.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
    else:
        console.setLevel(logging.WARNING)
        console.setFormatter(OneLineFormatter())
    handlers: list[logging.Handler] = [console]
    if log_file is not None:
        # opened now, so that a path it cannot be written to is refused at once (OSError)
        file_handler = _QuietFileHandler(log_file, encoding="utf-8")
        file_handler.setLevel(logging.INFO)
        file_handler.setFormatter(logging.Formatter(
            "%(asctime)s %(levelname)s %(threadName)s %(name)s: %(message)s"))
        handlers.append(file_handler)
    saved_level = root.level
    root.setLevel(logging.INFO if (verbose or log_file is not None) else logging.WARNING)
    for handler in handlers:
        root.addHandler(handler)

    def undo() -> None:
        for handler in handlers:
            root.removeHandler(handler)
            handler.close()
        root.setLevel(saved_level)

    return undo
