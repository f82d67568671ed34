"""Can Qt open a window here? Checked before ``find-plugin gui`` starts Qt.

Qt's X11 platform plugin (xcb) needs system libraries that a desktop usually has and a minimal
or container install often does not; without them Qt prints a page about plugins and aborts
(SIGABRT, exit code 134). :func:`qt_display_problem` finds out first — no display at all, or
the missing libraries with the one ``apt-get`` line that installs them — and returns one line
saying what to do. Qt itself is not imported here.
"""

from __future__ import annotations

import ctypes
import os
import sys

#: The shared libraries Qt 6's xcb platform plugin (and PySide6's Qt libraries) load, with the
#: Debian/Ubuntu package of each (read from the plugin's ELF dependencies, PySide6 6.12; Qt
#: loads libxcb-cursor at run time since Qt 6.5).
XCB_LIBRARIES = {
    "libxcb.so.1": "libxcb1",
    "libX11.so.6": "libx11-6",
    "libX11-xcb.so.1": "libx11-xcb1",
    "libxcb-cursor.so.0": "libxcb-cursor0",
    "libxcb-glx.so.0": "libxcb-glx0",
    "libxcb-icccm.so.4": "libxcb-icccm4",
    "libxcb-image.so.0": "libxcb-image0",
    "libxcb-keysyms.so.1": "libxcb-keysyms1",
    "libxcb-randr.so.0": "libxcb-randr0",
    "libxcb-render.so.0": "libxcb-render0",
    "libxcb-render-util.so.0": "libxcb-render-util0",
    "libxcb-shape.so.0": "libxcb-shape0",
    "libxcb-shm.so.0": "libxcb-shm0",
    "libxcb-sync.so.1": "libxcb-sync1",
    "libxcb-util.so.1": "libxcb-util1",
    "libxcb-xfixes.so.0": "libxcb-xfixes0",
    "libxcb-xkb.so.1": "libxcb-xkb1",
    "libxkbcommon.so.0": "libxkbcommon0",
    "libxkbcommon-x11.so.0": "libxkbcommon-x11-0",
    "libfontconfig.so.1": "libfontconfig1",
    "libfreetype.so.6": "libfreetype6",
    "libEGL.so.1": "libegl1",
    "libGL.so.1": "libgl1",
    "libglib-2.0.so.0": "libglib2.0-0",
    "libdbus-1.so.3": "libdbus-1-3",
}

#: The README's install line: every package above.
APT_LINE = "sudo apt-get install -y " + " ".join(dict.fromkeys(XCB_LIBRARIES.values()))


def missing_libraries(names=XCB_LIBRARIES) -> list[str]:
    """Return the shared libraries of ``names`` that the dynamic loader cannot load."""
    missing = []
    for soname in names:
        try:
            ctypes.CDLL(soname)
        except OSError:
            missing.append(soname)
    return missing


def _platform() -> str:
    """The Qt platform plugin Qt will try: QT_QPA_PLATFORM's first name, else "xcb" on X11
    and "wayland" on a Wayland session, "" elsewhere (macOS, Windows: nothing to check)."""
    chosen = os.environ.get("QT_QPA_PLATFORM", "").split(";")[0].split(":")[0].strip()
    if chosen:
        return chosen
    if not sys.platform.startswith("linux"):
        return ""
    return "wayland" if os.environ.get("WAYLAND_DISPLAY") else "xcb"


def qt_display_problem() -> str:
    """Return why Qt cannot open a window here, with what to do, or "" when it can."""
    platform = _platform()
    if platform != "xcb":
        return ""
    if not os.environ.get("DISPLAY"):
        return ("no display: DISPLAY is not set (no X server); run it on a desktop, over ssh -X, "
                "under xvfb-run, or with QT_QPA_PLATFORM=offscreen for a window nobody sees")
    missing = missing_libraries()
    if not missing:
        return ""
    packages = " ".join(dict.fromkeys(XCB_LIBRARIES[m] for m in missing))
    return (f"Qt cannot open a window on X11: missing system libraries {', '.join(missing)}; "
            f"on Debian/Ubuntu: sudo apt-get install -y {packages} (all Qt needs: README, "
            "'Windows on a desktop')")
