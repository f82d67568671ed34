"""``bench survey``'s command line (the module:cli convention); the runs themselves are the
stored benchmark (benchmarks/survey.md), too long for the test suite."""

from __future__ import annotations

import argparse

import pytest

from find_plugin.bench import survey as bench


def parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    return parser.parse_args(list(argv))


def test_defaults_and_options():
    args = parse()
    assert args.seed == 0 and not args.quick and args.method == bench.DEFAULT_METHOD
    assert args.parts == "discovery,drift,recovery" and args.json is None
    args = parse("--seed", "3", "--quick", "--json", "x.json", "--parts", "recovery")
    assert args.seed == 3 and args.quick and str(args.json) == "x.json"


@pytest.mark.parametrize("parts", ["", "nothing", "drift,bogus"])
def test_unknown_parts_are_refused_before_anything_runs(parts, tmp_path):
    with pytest.raises(SystemExit, match="--parts"):
        bench.run(parse("--parts", parts, "--output", str(tmp_path)))
    assert list(tmp_path.iterdir()) == []
