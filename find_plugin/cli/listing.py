"""``find-plugin methods`` and ``find-plugin backends``: what is installed, and from where.

Both registries are asked (so the entry points of other installed distributions are loaded),
unlike ``--help``, which only names them (:mod:`.catalogue`).
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from typing import TextIO

from .catalogue import DEFAULT_METHOD, DEFAULT_TRACKING_METHOD


def add_methods_arguments(parser: argparse.ArgumentParser) -> None:
    """``methods`` has no options."""


def _traits(info) -> str:
    words = ["model-based (fits the PSF, finishes at its estimate)" if info.model_based
             else "gradient"]
    if info.needs_snr:
        words.append("told an SNR")
    if info.needs_photons:
        words.append("needs photon counts")
    if info.wants_centre:
        words.append("measures the centre every iteration")
    if info.tracks:
        words.append("tracks a moving emitter")
    return ", ".join(words)


def run_methods_cli(args: argparse.Namespace, stream: TextIO | None = None) -> int:
    """Print every registered method: name, description, traits and the module behind it."""
    from ..core.methods.registry import registered_methods, unavailable_methods

    out = stream or sys.stdout
    defaults = {DEFAULT_METHOD: "default of focus and survey",
                DEFAULT_TRACKING_METHOD: "default of track"}
    for info in registered_methods():
        tag = f" ({defaults[info.name]})" if info.name in defaults else ""
        out.write(f"{info.name}{tag}: {info.label}\n")
        for text in (info.description, f"{_traits(info)}; from {info.origin}"):
            out.write(textwrap.fill(text, 96, initial_indent="    ",
                                    subsequent_indent="    ", break_on_hyphens=False) + "\n")
    for name, why in unavailable_methods().items():
        out.write(f"{name}: not available: {why}\n")
    return 0


def add_backends_arguments(parser: argparse.ArgumentParser) -> None:
    """``backends`` has no options."""


def run_backends_cli(args: argparse.Namespace, stream: TextIO | None = None) -> int:
    """Print every registered stage and counter backend: role, scheme, what it opens and the
    opener behind it."""
    from ..instruments.backends import registered_backends

    out = stream or sys.stdout
    out.write("simulated (--stage and --counter both): the built-in simulated microscope\n")
    for backend in registered_backends():
        opener = backend.opener if isinstance(backend.opener, str) else (
            f"{backend.opener.__module__}:{backend.opener.__qualname__}")
        out.write(f"{backend.role} {backend.scheme}: {backend.description} [{opener}]\n")
    return 0
