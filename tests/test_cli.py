"""The ``find-plugin`` command line as a user meets it (a real subprocess)."""

import subprocess
import sys

from find_plugin.cli import build_parser
from find_plugin.cli.commands import _exit_code
from find_plugin.cli.errors import EXIT_HARDWARE_FAULT
from find_plugin.loops import columns as C


def find_plugin(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "find_plugin", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_every_command_is_listed():
    parser, leaves = build_parser()
    text = parser.format_help()
    for command in ("focus", "track", "survey", "gui", "sim-server", "report", "bench"):
        assert command in text
    from find_plugin.cli import BENCHMARKS, COMMANDS

    assert len(leaves) == len(COMMANDS) + len(BENCHMARKS)
    assert {"paper", "compare", "io", "soak", "hardware", "survey", "tracking"} <= set(BENCHMARKS)


def test_focus_on_the_simulator_prints_the_csv_and_where_it_ended(tmp_path):
    proc = find_plugin("focus", "--seed", "3", "--output", str(tmp_path), "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert f"wrote {tmp_path}" in proc.stdout
    assert "focus ended focused" in proc.stdout
    assert len(list(tmp_path.glob("*.csv"))) == 1


def test_bad_parameter_is_one_clear_error_and_exit_2(tmp_path):
    proc = find_plugin("focus", "--dwell", "-1", "--output", str(tmp_path))
    assert proc.returncode == 2
    assert "--dwell = -1.0: must be" in proc.stderr and "Traceback" not in proc.stderr
    assert not list(tmp_path.glob("*.csv"))  # refused before any hardware or file


def test_help_of_a_subcommand_shows_its_options():
    proc = find_plugin("track", "--help")
    assert proc.returncode == 0
    assert "--duration" in proc.stdout and "--stage" in proc.stdout


def test_a_recorded_hardware_fault_gives_a_nonzero_exit_code():
    assert _exit_code(0, {C.STATUS: "focused"}) == 0
    assert _exit_code(0, {C.STATUS: "error"}) == EXIT_HARDWARE_FAULT
    assert _exit_code(1, {C.STATUS: "error"}) == 1
    assert _exit_code(0, None) == 0
