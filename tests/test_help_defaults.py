"""Help that tells the truth: every option states its real default and unit.

The help is read from each sub-command's parser (what ``--help`` prints); the stated default is
compared with the parser's own, the job commands' defaults with their Procedures' parameters,
and the names the help lists (cli/catalogue.py, kept free of heavy imports) with the registries.
"""

from __future__ import annotations

import argparse
import re

import pytest

from find_plugin.cli import BENCHMARKS, COMMANDS, _load, build_parser
from find_plugin.cli import catalogue as K


def _leaves() -> dict[str, argparse.ArgumentParser]:
    parser, leaves = build_parser()
    names = {spec: name for name, (spec, _) in COMMANDS.items()}
    names |= {spec: f"bench {name}" for name, (spec, _) in BENCHMARKS.items()}
    out = {}
    for spec, leaf in leaves.items():
        add_arguments, _ = _load(spec)
        add_arguments(leaf)
        out[names[spec]] = leaf
    return out


def _shown(value) -> list[str]:
    """The ways a default may be written in a help line."""
    if isinstance(value, (tuple, list)):
        return [",".join(f"{v:g}" for v in value), ",".join(f"{v:.2f}" for v in value)]
    if isinstance(value, float):
        return [f"{value:g}", repr(value)]
    return [str(value)]


def _help(action: argparse.Action) -> str:
    return " ".join(str(action.help or "").split())


def _checked(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions
            if a.help != argparse.SUPPRESS and a.option_strings
            and not isinstance(a, (argparse._HelpAction, argparse._StoreTrueAction,
                                   argparse._StoreFalseAction, argparse._VersionAction))
            and a.dest not in ("verbose", "log_file")]


def default_problems(parser: argparse.ArgumentParser) -> list[str]:
    """Return every option whose help does not state the parser's default."""
    problems = []
    for action in _checked(parser):
        text = _help(action)
        flag = action.option_strings[-1]
        if "default" not in text:
            problems.append(f"{flag}: no default in {text!r}")
        elif action.default not in (None, ""):
            stated = [f"default{sep}{v}" for v in _shown(action.default)
                      for sep in (" ", ": ", " '")]
            if not any(re.search(re.escape(s) + r"(?![\w.])", text) for s in stated):
                problems.append(f"{flag}: parser default {action.default!r}, help {text!r}")
    return problems


LEAVES = _leaves()


@pytest.mark.parametrize("name", sorted(LEAVES))
def test_every_option_states_the_parsers_default(name):
    assert not default_problems(LEAVES[name])


def test_every_command_and_benchmark_is_checked():
    assert set(LEAVES) == set(COMMANDS) | {f"bench {b}" for b in BENCHMARKS}


def test_the_checker_catches_a_wrong_or_missing_default():
    parser = argparse.ArgumentParser()
    parser.add_argument("--dwell", type=float, default=0.002, help="dwell in s (default 0.01)")
    parser.add_argument("--eps", type=float, default=0.1, help="tolerance")
    parser.add_argument("--box", type=float, default=2.0, help="box in µm (default 2)")
    problems = default_problems(parser)
    assert len(problems) == 2 and problems[0].startswith("--dwell") and "--eps" in problems[1]


# -- the job commands' defaults are their Procedures' ------------------------------------------
def _procedures():
    from find_plugin.procedures.focus import FocusProcedure
    from find_plugin.procedures.survey import SurveyProcedure
    from find_plugin.procedures.track import TrackProcedure

    return {"focus": FocusProcedure, "track": TrackProcedure, "survey": SurveyProcedure}


#: flag dest -> Procedure parameter (the rest map through commands._COMMON_MAP).
EXTRA = {"seed": "seed", "scenario": "scenario", "psf": "psf", "stage": "stage_address",
         "counter": "counter_address", "duration": "duration", "decimate": "decimate",
         "trace_periods": "trace_periods", "scan_dwell": "scan_dwell",
         "reference_every": "reference_interval", "search_budget": "search_budget",
         "max_scan_hours": "max_scan_hours"}
UNITS = {"s": " s", "um": "µm", "cps": "counts/s"}


@pytest.mark.parametrize("command", ["focus", "track", "survey"])
def test_job_defaults_are_the_procedures_and_the_help_names_the_unit(command):
    from pymeasure.experiment.parameters import Parameter

    from find_plugin.cli.commands import _COMMON_MAP

    procedure = _procedures()[command]
    mapping = {**_COMMON_MAP, **EXTRA}
    checked = 0
    for action in _checked(LEAVES[command]):
        param = getattr(procedure, mapping.get(action.dest, "-"), None)
        if not isinstance(param, Parameter):
            continue
        checked += 1
        if action.default is not None:
            assert action.default == param.default, (action.dest, action.default, param.default)
        unit = UNITS.get(getattr(param, "units", None) or "")
        if unit:
            assert unit in _help(action), (action.dest, _help(action))
    assert checked >= 12
    if command == "survey":
        p = procedure
        assert LEAVES[command].get_default("pixel") == (p.scan_pixel_x.default,
                                                        p.scan_pixel_y.default)


def test_track_hides_the_budget_it_does_not_have():
    from find_plugin.procedures.track import TrackProcedure

    assert not hasattr(TrackProcedure, "max_iterations")
    assert "--max-iterations" not in LEAVES["track"].format_help()
    assert "--max-iterations" in LEAVES["focus"].format_help()


def test_the_names_the_help_lists_are_the_registries():
    from find_plugin.core.methods import DEFAULT_METHOD, DEFAULT_TRACKING_METHOD, method_names
    from find_plugin.instruments.backends import schemes
    from find_plugin.procedures.base import HARDWARE_DEFAULTS
    from find_plugin.sim.optics import DEFAULT_PSF, psf_names
    from find_plugin.sim.scenarios import scenario_names

    builtin = len(K.builtin_methods())  # in order; then the installed ones, in any order
    assert builtin >= 8
    assert K.method_choices()[:builtin] == method_names()[:builtin]
    assert sorted(K.method_choices()) == sorted(method_names())
    for role in ("stage", "counter"):
        assert sorted(K.scheme_choices(role)) == sorted(schemes(role))
    assert (K.DEFAULT_METHOD, K.DEFAULT_TRACKING_METHOD) == (DEFAULT_METHOD,
                                                             DEFAULT_TRACKING_METHOD)
    assert list(K.PSFS) == list(psf_names()) and K.DEFAULT_PSF == DEFAULT_PSF
    assert list(K.SCENARIOS) == list(scenario_names())
    assert K.HARDWARE_SIGMA_UM == pytest.approx(tuple(HARDWARE_DEFAULTS.sigma_um))
    assert K.HARDWARE_PEAK_RATE_CPS == HARDWARE_DEFAULTS.peak_rate_cps
    assert K.HARDWARE_BACKGROUND_CPS == HARDWARE_DEFAULTS.background_cps
    for name in psf_names():  # the summary the help prints covers every preset
        family = re.sub(r"-?\d+(\.\d+)?um$", "", name.replace("+", "-"))
        assert family.split("-")[0] in K.PSF_SUMMARY


@pytest.mark.parametrize("group", ["console_scripts", K.METHOD_GROUP, K.BACKEND_GROUP])
def test_the_help_finds_the_entry_points_importlib_metadata_finds(group):
    from importlib import metadata

    assert sorted(K._entry_point_names(group)) == sorted(
        e.name for e in metadata.entry_points(group=group))


def test_sigma_help_gives_the_real_hardware_default():
    text = _help(next(a for a in LEAVES["focus"]._actions if a.dest == "sigma"))
    assert "0.12,0.10,0.37" in text and "0.107" not in text


def test_a_value_is_checked_against_the_live_registry():
    parser = LEAVES["focus"]
    assert parser.parse_args(["--method", "paper"]).method == "paper"
    with pytest.raises(SystemExit):
        parser.parse_args(["--method", "no-such-method"])


def test_bench_help_lists_every_benchmark_with_its_duration(capsys):
    from find_plugin.cli import main

    with pytest.raises(SystemExit) as stop:
        main(["bench", "--help"])
    assert stop.value.code == 0
    text = capsys.readouterr().out
    for name, (_, help_text) in BENCHMARKS.items():
        assert name in text
        assert re.search(r"~\d+(\.\d+)? (s|min|h)\b", help_text), (name, help_text)
