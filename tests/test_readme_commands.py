"""Every README line works as written.

The commands are read from README.md itself: every ``bash`` block line and every ``python``
block. ``find-plugin`` lines run as they are, with only their output paths replaced (``/tmp/fp``
-> a temporary directory); the README's first command runs in the repository root and must
leave nothing git would report. Not run: ``pip install`` (the package under test is installed;
its extras are checked against pyproject.toml), ``pytest`` (this is it), ``apt-get`` (its
packages are checked against the list ``find-plugin gui`` checks), and the long benchmarks the
Benchmarks section names (minutes to hours: parsed only, with ``--quick`` or ``--emitters``).
Every ``--flag`` the README names must exist, and the flags of each command's synopsis must be
that command's.
"""

from __future__ import annotations

import os
import re
import shlex
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from find_plugin.cli import BENCHMARKS, COMMANDS, _load, build_parser

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text(encoding="utf-8")
OUTPUT_PREFIX = "/tmp/fp"


def blocks(language: str) -> list[str]:
    return re.findall(rf"^```{language}\n(.*?)^```", README, re.MULTILINE | re.DOTALL)


def bash_commands() -> list[str]:
    out = []
    for block in blocks("bash"):
        for line in block.splitlines():
            line = line.split(" #")[0].strip()
            out += [part.strip() for part in line.split("&&") if part.strip()]
    return out


COMMAND_LINES = bash_commands()
FIND_LINES = [c for c in COMMAND_LINES if c.startswith("find-plugin ")]


def _argv(line: str, out: Path) -> tuple[list[str], bool]:
    """The find-plugin line as an argv for ``python -m find_plugin`` (output paths replaced),
    and whether it runs in the background (``&``)."""
    background = line.endswith("&")
    words = shlex.split(line.rstrip("&").replace(OUTPUT_PREFIX, str(out)))
    return [sys.executable, "-m", "find_plugin", *words[1:]], background


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _reads_output_of(line: str, earlier: str) -> bool:
    """Whether ``line`` reads a file that ``earlier`` writes: a ``/tmp/fp/<stem>...`` path of
    ``line`` (not its own ``--output``) starting with the stem of ``earlier``'s ``--output``."""
    found = re.search(r"--output (\S+)", earlier)
    if not found or found.group(1).endswith("/"):
        return False
    stem = Path(found.group(1)).stem
    own = re.search(r"--output (\S+)", line)
    paths = set(re.findall(re.escape(OUTPUT_PREFIX) + r"/(\S+)", line))
    if own:
        paths.discard(own.group(1).removeprefix(OUTPUT_PREFIX + "/"))
    return any(Path(p).name.startswith(stem) for p in paths)


def _chains(lines: list[str]) -> list[list[str]]:
    """The lines in chains that must run in order (a line after the line whose output it
    reads); different chains are independent."""
    chains: list[list[str]] = []
    for line in lines:
        for chain in chains:
            if any(_reads_output_of(line, earlier) for earlier in chain):
                chain.append(line)
                break
        else:
            chains.append([line])
    return chains


def _run_line(argv: list[str], env: dict, out: Path) -> subprocess.CompletedProcess:
    """Run one foreground README line (``gui``: alive after 10 s, then terminated)."""
    if argv[3:4] == ["gui"]:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, env=env)
        time.sleep(10)
        alive = proc.poll() is None
        proc.terminate()
        try:  # a loaded machine may still be starting the window when the signal comes
            stdout, stderr = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            stdout, stderr = proc.communicate()
            return subprocess.CompletedProcess(argv, -9, stdout,
                                               stderr + "\nnot closed 120 s after SIGTERM")
        return subprocess.CompletedProcess(argv, 0 if alive else proc.returncode, stdout,
                                           stderr)
    return subprocess.run(argv, capture_output=True, text=True, timeout=600, env=env, cwd=out)


@pytest.fixture(scope="module")
def ran(tmp_path_factory) -> dict[str, subprocess.CompletedProcess | str]:
    """Run every find-plugin line of the README: the background ones (``&``) first, then the
    others, each chain of lines that read an earlier line's output in order and the chains
    side by side (3 at a time); {line: process or why skipped}."""
    out = tmp_path_factory.mktemp("fp")
    results: dict[str, subprocess.CompletedProcess | str] = {}
    background = []
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    foreground = []
    try:
        for line in FIND_LINES:
            argv, in_background = _argv(line, out)
            if not in_background:
                foreground.append(line)
                continue
            ports = [int(p) for p in re.findall(r"port (\d+)", line)]
            if not all(_port_free(p) for p in ports):
                results[line] = f"ports {ports} are in use here"
                continue
            proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                    text=True, env=env)
            background.append(proc)
            for _ in ports:
                proc.stdout.readline()  # "... emulator listening on 127.0.0.1:PORT"
            results[line] = "started"
        server_failed = any(v != "started" for v in results.values())

        def run_chain(chain: list[str]) -> None:
            for line in chain:
                if "socket://127.0.0.1" in line and server_failed:
                    results[line] = "the sim-server line did not start"
                    continue
                results[line] = _run_line(_argv(line, out)[0], env, out)

        with ThreadPoolExecutor(max_workers=3) as pool:
            for future in [pool.submit(run_chain, c) for c in _chains(foreground)]:
                future.result()
    finally:
        for proc in background:
            proc.terminate()
            proc.communicate(timeout=30)
    return results


def test_the_lines_that_read_an_earlier_output_run_after_it():
    chains = _chains(FIND_LINES)
    by_line = {line: chain for chain in chains for line in chain}
    report = next(line for line in FIND_LINES if line.startswith("find-plugin report"))
    writer = by_line[report][by_line[report].index(report) - 1]
    assert "--output" in writer and "survey" in writer


def test_the_readme_has_the_commands_it_should():
    assert "python3 -m pip install -e . && find-plugin focus" in README
    assert "find-plugin focus" in COMMAND_LINES and len(FIND_LINES) >= 10
    assert any(line.endswith("&") for line in FIND_LINES)


@pytest.mark.parametrize("line", [c for c in FIND_LINES if c != "find-plugin focus"])
def test_readme_command_runs(ran, line):
    result = ran[line]
    if isinstance(result, str):
        if result == "started":
            return
        pytest.skip(result)
    assert result.returncode == 0, f"{line}\n{result.stdout[-2000:]}\n{result.stderr[-2000:]}"
    if "--output" in line:
        assert "wrote " in result.stdout
    if line.startswith(("find-plugin focus", "find-plugin track")):
        assert "ended" in result.stdout


def test_the_first_command_leaves_the_tree_clean():
    """``find-plugin focus`` in the repository root writes into data/, which git ignores."""
    proc = subprocess.run([sys.executable, "-m", "find_plugin", "focus", "--quiet"], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    written = [Path(w) for w in re.findall(r"^wrote (.+)$", proc.stdout, re.MULTILINE)]
    assert written, proc.stdout
    try:
        for path in written:
            path = path if path.is_absolute() else ROOT / path
            assert path.parent == ROOT / "data", path
            ignored = subprocess.run(["git", "check-ignore", "-q", str(path)], cwd=ROOT)
            if ignored.returncode == 128:
                pytest.skip("not a git checkout")
            assert ignored.returncode == 0, f"{path} is not ignored by git"
    finally:
        for path in written:
            (path if path.is_absolute() else ROOT / path).unlink(missing_ok=True)


def test_install_and_test_lines_name_real_extras():
    import tomllib

    extras = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"])
    installs = [c for c in COMMAND_LINES if "pip install" in c]
    assert installs
    for line in installs:
        for group in re.findall(r"\.\[([^\]]*)\]", line):
            assert set(group.split(",")) <= extras, line


def test_the_readme_test_command_is_what_ci_runs():
    """The README's install-and-test line is exactly the one ``.ci/run`` runs (``-q`` aside)."""
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    readme = next(c for c in COMMAND_LINES if c.startswith("python3 -m pytest"))
    install = next(c for c in COMMAND_LINES if "pip install -e \".[test" in c)
    assert f"{install.replace('pip install -e', 'pip install -q -e')} && {readme}" in ci


def test_the_apt_line_is_what_find_plugin_gui_checks():
    from find_plugin.cli.desktop import APT_LINE, XCB_LIBRARIES

    apt = [c for c in COMMAND_LINES if "apt-get install" in c]
    assert apt == [APT_LINE]
    assert set(apt[0].split()[4:]) == set(XCB_LIBRARIES.values())


@pytest.mark.parametrize("index", range(len(blocks("python"))))
def test_readme_python_block_runs(tmp_path, index):
    script = tmp_path / "example.py"
    script.write_text(blocks("python")[index], encoding="utf-8")
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip()


def test_the_api_example_opens_focuses_and_reads_the_outcome(tmp_path):
    api = next(b for b in blocks("python") if "open_hardware()" in b)
    assert "loops import FocusOptions, focus" in api and "FocusOptions(clock=hw.clock)" in api
    assert "outcome" in api and len(api.splitlines()) <= 14
    script = tmp_path / "api.py"
    script.write_text(api, encoding="utf-8")
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    status, measurements, *_ = proc.stdout.split()
    assert status == "focused" and int(measurements) > 0
    assert float(proc.stdout.split()[-1]) > 0.8


# -- flags ------------------------------------------------------------------------------------
def _parsers() -> dict[str, object]:
    parser, leaves = build_parser()
    names = {spec: name for name, (spec, _) in COMMANDS.items()}
    names |= {spec: f"bench {name}" for name, (spec, _) in BENCHMARKS.items()}
    out = {"": parser}
    for spec, leaf in leaves.items():
        add_arguments, _ = _load(spec)
        add_arguments(leaf)
        out[names[spec]] = leaf
    return out


PARSERS = _parsers()


def _flags(parser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings}


def test_every_flag_the_readme_names_exists():
    """Every ``--flag`` of the README is find-plugin's (the test line's pytest flags aside)."""
    known = set().union(*(_flags(p) for p in PARSERS.values()))
    text = "\n".join(line for line in README.splitlines() if "python3 -m pytest" not in line)
    named = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", text))
    assert named - known == set()


def test_each_synopsis_uses_its_own_commands_flags():
    rows = re.findall(r"^\| `find-plugin ([^`]+)` \|", README, re.MULTILINE)
    assert len(rows) >= 9
    for row in rows:
        words = row.replace("\\|", "|").split()
        names = words[1].split("|") if words[0] == "bench" else [words[0]]
        for name in names:
            parser = PARSERS[f"bench {name}" if words[0] == "bench" else name]
            flags = set(re.findall(r"--[a-z][a-z0-9-]*", row))
            assert flags <= _flags(parser), (row, name, flags - _flags(parser))


LONG = {"hardware": ["--quick"], "compare": ["--quick"], "tracking": ["--quick"],
        "survey": ["--quick"], "psf": ["--quick"], "soak": ["--emitters", "50"]}


@pytest.mark.parametrize("name", sorted(set(re.findall(r"\*\*`bench (\w+)`\*\*", README))))
def test_each_benchmark_the_readme_describes_parses(name):
    """The long ones parse only (minutes to hours); bench paper runs above, io here."""
    parser = PARSERS[f"bench {name}"]
    parser.parse_args(LONG.get(name, ["--quick"]))
    if name == "io":
        proc = subprocess.run([sys.executable, "-m", "find_plugin", "bench", "io", "--quick"],
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0 and "in-process" in proc.stdout, proc.stderr
