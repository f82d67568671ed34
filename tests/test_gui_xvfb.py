"""The windows on a real X11 display: under Xvfb, where it is installed.

The other GUI tests run Qt's offscreen platform, which needs none of the X11 libraries a desktop
install may lack. Here a FocusWindow opens on an Xvfb server through Qt's xcb plugin, runs a
focus, and the X server's own screen is grabbed (a real screenshot, not a widget rendering):
it must show the window, and the window's plots must hold the run's data. Without Xvfb these
tests skip; without Qt's xcb libraries they skip with the line ``find-plugin gui`` prints.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_window_runs import stop_when, window_up_for  # the same check as SIGINT, SIGHUP

from find_plugin.cli import desktop

SCREENSHOTS = Path(__file__).resolve().parent / "_artifacts" / "screenshots"

#: Run in a fresh interpreter on the Xvfb display: open the focus window, run a focus, grab
#: the screen; print what the plots hold as JSON.
_SCRIPT = r"""
import json, sys, tempfile, time
from find_plugin.cli.desktop import qt_display_problem
problem = qt_display_problem()
if problem:
    print(json.dumps({"skip": problem}))
    sys.exit(0)
from pymeasure.display.Qt import QtWidgets
from find_plugin.gui.windows import FocusWindow

app = QtWidgets.QApplication(sys.argv[:1])
window = FocusWindow(None, directory=tempfile.mkdtemp())
window.setGeometry(0, 0, 1400, 900)
window.show()
done = []
window.manager.finished.connect(done.append)
window.queue_button.click()
deadline = time.monotonic() + 120
while not done and time.monotonic() < deadline:
    app.processEvents()
    time.sleep(0.02)
settle = time.monotonic() + 2 * window.tab.refresh_time + 1.0
while time.monotonic() < settle:  # the tab draws the last rows
    app.processEvents()
    time.sleep(0.02)
app.primaryScreen().grabWindow(0).save(sys.argv[1])
view = window.tab.views[0]
count = lambda role: int(view.items[role].getData()[0].size)
print(json.dumps({
    "platform": app.platformName(), "finished": bool(done),
    "colour": view.color.getRgb()[:3],
    "intensity": count("intensity"), "samples": count("sample_intensity"),
    "probes": count("probe_intensity"), "xy_path": count("xy_path"),
    "final": [float(v) for v in view.items["final"].getData()[1]],
    "title": window.tab.intensity_plot.titleLabel.text,
    "legend": [label.text for _, label in window.tab.xy_legend.items]}))
window.close()
"""


@pytest.fixture(scope="module")
def display():
    """An Xvfb server (":N"), or skip."""
    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is not installed (apt-get install xvfb)")
    read, write = os.pipe()
    server = subprocess.Popen(["Xvfb", "-displayfd", str(write), "-screen", "0", "1400x900x24",
                               "-nolisten", "tcp"], pass_fds=(write,),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(write)
    with os.fdopen(read) as pipe:
        number = pipe.readline().strip()
    if not number:
        server.kill()
        pytest.skip("Xvfb did not start")
    yield f":{number}"
    server.terminate()
    server.wait(10)


def _env(display: str) -> dict:
    return {**os.environ, "DISPLAY": display, "QT_QPA_PLATFORM": "xcb"}


def test_a_real_window_runs_a_focus_and_its_screenshot_shows_the_plots(display):
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    shot = SCREENSHOTS / "xvfb_focus.png"
    proc = subprocess.run([sys.executable, "-c", _SCRIPT, str(shot)], env=_env(display),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    if "skip" in result:
        pytest.skip(result["skip"])
    assert result["platform"] == "xcb" and result["finished"]
    # the plots hold the run: samples, the check's centre and probes, the final intensity
    assert result["intensity"] >= 1 and result["samples"] >= 1 and result["probes"] >= 6
    assert result["xy_path"] >= 2
    assert len(result["final"]) == 1 and result["final"][0] > 0.8
    assert "t_focus" in result["title"] and "measurements" in result["title"]
    assert any("final intensity" in t for t in result["legend"])
    # the screen itself shows the window, with the run's colour in its plots
    import matplotlib.image

    image = (matplotlib.image.imread(shot)[..., :3] * 255).round().astype(int)
    assert image.shape[:2] == (900, 1400)
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 200  # not a blank screen
    colour = np.array(result["colour"])
    run_pixels = np.all(np.abs(image - colour) <= 40, axis=-1)
    assert run_pixels.sum() > 200, run_pixels.sum()
    top, left = np.argwhere(run_pixels).min(axis=0)
    assert top > 50 and left > 150  # inside the plots, right of the inputs dock


def test_find_plugin_gui_starts_on_x11_and_closes_on_sigterm(display):
    if desktop.missing_libraries():
        pytest.skip(desktop.qt_display_problem())
    proc = subprocess.Popen([sys.executable, "-m", "find_plugin", "--verbose", "gui", "focus"],
                            env=_env(display), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    stop_when(proc, window_up_for(2.0), signal.SIGTERM)  # exit 130, no traceback


def test_missing_qt_libraries_are_named_with_the_apt_line(monkeypatch, capsys):
    from find_plugin.cli import main

    monkeypatch.setenv("DISPLAY", ":99")
    monkeypatch.delenv("QT_QPA_PLATFORM", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.setattr(desktop, "missing_libraries",
                        lambda names=None: ["libxcb-icccm.so.4", "libxcb-keysyms.so.1"])
    assert main(["gui"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: Qt cannot open a window on X11")
    assert "sudo apt-get install -y libxcb-icccm4 libxcb-keysyms1" in err
    assert len(err.splitlines()) == 1


def test_no_display_is_said_in_one_line(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("QT_QPA_PLATFORM", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    assert "DISPLAY is not set" in desktop.qt_display_problem()
    monkeypatch.setenv("QT_QPA_PLATFORM", "offscreen")
    assert desktop.qt_display_problem() == ""


def test_the_library_check_sees_a_missing_library():
    assert desktop.missing_libraries({"libc.so.6": "libc6"}) == []
    assert desktop.missing_libraries({"libno-such-find-plugin.so.9": "x"}) == [
        "libno-such-find-plugin.so.9"]
