"""The ``find-plugin`` command line.

Every command defaults to the built-in simulator, so ``find-plugin focus`` shows a focus with no
hardware attached. Sub-command modules are imported only when used, so that a headless
benchmark never imports Qt.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from . import commands

# command -> (module, help); each module provides add_arguments(parser) and run(args) -> int
COMMANDS = {
    **commands.COMMANDS,
    "gui": ("find_plugin.cli:gui", "open the experiment window"),
    "sim-server": ("find_plugin.sim.server:cli", "serve the emulators on loopback TCP"),
}
BENCHMARKS = {
    "paper": ("find_plugin.bench.paper:cli", "reproduce the paper's figures"),
    "compare": ("find_plugin.bench.compare:cli", "FiND variants against the baselines"),
    "io": ("find_plugin.bench.io:cli", "software overhead per measurement"),
    "soak": ("find_plugin.bench.soak:cli", "simulated overnight survey with faults"),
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
    """Open the chosen PyMeasure window and run the Qt event loop until it is closed."""
    from ..gui.windows import main as window_main

    return window_main(args.kind)


def _add(subparsers, table: dict, made: dict) -> None:
    for command, (spec, help_text) in table.items():
        parser = subparsers.add_parser(command, help=help_text, description=help_text)
        parser.set_defaults(_spec=spec)
        made[spec] = parser


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """Return the top-level parser and its leaf sub-parsers by module spec.

    Sub-command options are added only for the command chosen, so that unused modules (Qt, the
    emulators) are never imported.
    """
    parser = argparse.ArgumentParser(
        prog="find-plugin",
        description="FiND: few-shot 3D focusing on point-like emitters (simulator by default).",
    )
    made: dict[str, argparse.ArgumentParser] = {}
    sub = parser.add_subparsers(dest="command", required=True)
    _add(sub, COMMANDS, made)
    bench = sub.add_parser("bench", help="run a benchmark and print its tables")
    _add(bench.add_subparsers(dest="benchmark", required=True), BENCHMARKS, made)
    return parser, made


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, leaves = build_parser()
    # First pass (help flags held back) finds the command; then its options are added.
    known, _ = parser.parse_known_args([a for a in argv if a not in ("-h", "--help")] or argv)
    add_arguments, run = _load(known._spec)
    add_arguments(leaves[known._spec])
    args = parser.parse_args(argv)
    try:
        code = run(args)
        return code if isinstance(code, int) else 0  # some runners return their results
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
