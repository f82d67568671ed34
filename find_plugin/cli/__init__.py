"""The ``find-plugin`` command line.

Every command defaults to the built-in simulator, so ``find-plugin focus`` shows a focus with no
hardware attached. Sub-command modules are imported only when used, so that a headless
benchmark never imports Qt.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading
from collections.abc import Sequence

from . import commands
from .errors import EXIT_BAD_INPUT, EXIT_INTERRUPTED, configure_logging, report

# command -> (module, help); each module provides add_arguments(parser) and run(args) -> int
COMMANDS = {
    **commands.COMMANDS,
    "gui": ("find_plugin.cli:gui", "open the experiment window"),
    "sim-server": ("find_plugin.sim.server:cli", "serve the emulators on loopback TCP"),
    "report": ("find_plugin.reports.report_cli:cli", "write the HTML report of a survey CSV"),
    "methods": ("find_plugin.cli.listing:methods", "list the focusing methods (installed ones "
                "too) with their traits"),
    "backends": ("find_plugin.cli.listing:backends", "list the stage and counter backends by "
                 "address scheme (installed ones too)"),
}
#: benchmark -> (module, help with its wall time on 2 cores, from the stored tables' own
#: "wall" figures in benchmarks/).
BENCHMARKS = {
    "paper": ("find_plugin.bench.paper:cli", "reproduce the paper's figures (~15 s)"),
    "compare": ("find_plugin.bench.compare:cli", "FiND variants against the baselines (~3 min)"),
    "io": ("find_plugin.bench.io:cli", "software overhead per measurement (~10 s)"),
    "startup": ("find_plugin.bench.startup:cli", "wall time of --help, of a focus and of the "
                "imports, against import numpy (~30 s)"),
    "soak": ("find_plugin.bench.soak:cli", "simulated overnight survey of 1,000 emitters with "
             "faults (~4 min; --emitters N for fewer)"),
    "hardware": ("find_plugin.bench.hardware:cli", "methods through the real drivers and "
                 "emulators, told only what a user knows (~24 min)"),
    "survey": ("find_plugin.bench.survey:cli", "discovery, drift following, lost-start "
               "recovery and close pairs of an unattended survey (~60 min)"),
    "psf": ("find_plugin.bench.psf:cli", "is \"focused\" right on realistic (vectorial) "
            "confocal PSFs: every focusing method through the real drivers (~2 h, estimated from a "
            "sample; --quick ~30 min)"),
    "tracking": ("find_plugin.bench.tracking:cli", "following a drifting emitter: error and "
                 "signal by drift speed, through the real drivers (~12 min)"),
}


def _load(spec: str):
    """Return (add_arguments, run) for ``module:name``.

    ``name`` selects a prefix: ``focus`` -> add_focus_arguments / run_focus_cli, ``cli`` ->
    add_arguments / run.
    """
    module_name, name = spec.split(":")
    module = importlib.import_module(module_name)
    if name == "cli":
        return module.add_arguments, module.run
    return getattr(module, f"add_{name}_arguments"), getattr(module, f"run_{name}_cli")


def add_gui_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``gui`` options."""
    parser.add_argument("kind", nargs="?", default="focus", choices=("focus", "track", "survey"),
                        help="which window to open (default: focus)")


def run_gui_cli(args: argparse.Namespace) -> int:
    """Open the chosen PyMeasure window and run the Qt event loop until it is closed; first
    check that Qt can open a window here (:mod:`.desktop`): if not, say what to install (exit
    code 2) instead of letting Qt abort."""
    from .desktop import qt_display_problem

    problem = qt_display_problem()
    if problem:
        sys.stderr.write(f"error: {problem}\n")
        return EXIT_BAD_INPUT
    from ..gui.windows import main as window_main

    return window_main(args.kind)


class HelpFormatter(argparse.HelpFormatter):
    """argparse's help, wrapped at spaces only (``ml-placed`` is never split at its hyphen)."""

    def _split_lines(self, text: str, width: int) -> list[str]:
        import textwrap

        return textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False)


def _add(subparsers, table: dict, made: dict) -> None:
    for command, (spec, help_text) in table.items():
        parser = subparsers.add_parser(command, help=help_text, description=help_text,
                                       formatter_class=HelpFormatter)
        parser.set_defaults(_spec=spec)
        made[spec] = parser


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """Return the top-level parser and its leaf sub-parsers by module spec.

    Sub-command options are added only for the command chosen, so that unused modules (Qt, the
    emulators) are never imported.
    """
    parser = argparse.ArgumentParser(
        prog="find-plugin", formatter_class=HelpFormatter,
        description="FiND: few-shot 3D focusing on point-like emitters (simulator by default).",
    )
    commands.add_logging_arguments(parser)
    made: dict[str, argparse.ArgumentParser] = {}
    sub = parser.add_subparsers(dest="command", required=True)
    _add(sub, COMMANDS, made)
    bench = sub.add_parser(
        "bench", help="run a benchmark and print its tables", formatter_class=HelpFormatter,
        description="Run a benchmark and print its tables (markdown); the stored ones are in "
                    "benchmarks/. Wall times are on 2 cores. Options of one benchmark: "
                    "find-plugin bench NAME --help.")
    bench_sub = bench.add_subparsers(dest="benchmark", required=True, metavar="NAME")
    _add(bench_sub, BENCHMARKS, made)
    parser.set_defaults(_choosers=(sub, bench_sub))
    return parser, made


def _chosen_spec(parser: argparse.ArgumentParser, argv: list[str]) -> str | None:
    """Return the module spec of the command ``argv`` names (None: none, e.g. ``bench
    --help``), from a first pass that neither prints help nor insists on a command."""
    choosers = parser.get_default("_choosers")
    for chooser in choosers:
        chooser.required = False
    try:
        known, _ = parser.parse_known_args([a for a in argv if a not in ("-h", "--help")])
    finally:
        for chooser in choosers:
            chooser.required = True
    return getattr(known, "_spec", None)


def _interrupt(signum, frame) -> None:
    from ..procedures.headless import Interrupted

    raise Interrupted(signum)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the process exit code (README "Exit codes").

    SIGTERM and SIGHUP are handled like Ctrl-C (a clean stop, exit code 130). Any error is one
    line on stderr (:func:`~.errors.report`); tracebacks only with ``--verbose`` or in the
    ``--log-file``.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, leaves = build_parser()
    # First pass (help flags held back) finds the command; then only its options are added.
    spec = _chosen_spec(parser, argv)
    if spec is None:  # no command, or only a group (bench): argparse's help or usage error
        parser.parse_args(argv)
        return EXIT_BAD_INPUT
    add_arguments, run = _load(spec)
    add_arguments(leaves[spec])
    args = parser.parse_args(argv)
    verbose = bool(getattr(args, "verbose", False))
    try:
        undo_logging = configure_logging(verbose, getattr(args, "log_file", None))
    except OSError as exc:
        sys.stderr.write(f"error: --log-file {args.log_file}: {exc.strerror or exc}; "
                         "choose a file in a directory you can write to\n")
        return EXIT_BAD_INPUT
    saved = {}
    if threading.current_thread() is threading.main_thread():
        for name in ("SIGTERM", "SIGHUP"):
            if hasattr(signal, name):
                saved[name] = signal.signal(getattr(signal, name), _interrupt)
    try:
        code = run(args)
        return code if isinstance(code, int) else 0  # some runners return their results
    except KeyboardInterrupt as exc:
        sys.stderr.write(f"\ninterrupted ({exc.args[0] if exc.args else 'SIGINT'})\n")
        return EXIT_INTERRUPTED
    except Exception as exc:  # noqa: BLE001 - the one place: a line, no traceback
        return report(exc, commands.FLAGS, verbose=verbose)
    finally:
        for name, handler in saved.items():
            signal.signal(getattr(signal, name), handler)
        undo_logging()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
