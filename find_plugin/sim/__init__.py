"""Simulated confocal microscope: sample physics, clock, byte-faithful emulators, transports.

Main entry points: :class:`SimulatedMicroscope` (clock + sample + E-727 and SR400 emulators),
:func:`make_scenario`, :class:`EmulatorAdapter` (in-process PyMeasure adapter) and
:class:`EmulatorServer` (loopback TCP).
"""

from __future__ import annotations

from typing import Any

from .adapter import EmulatorAdapter, EmulatorDisconnectedError, EmulatorTimeoutError
from .clock import RealClock, SimClock
from .emulator import ByteEmulator, ByteFaults
from .field import FieldSpec, coarse_positions_um, emitter_list_csv, random_field
from .microscope import SimulatedMicroscope
from .optics import PSF_PRESETS, GaussianPSF, PSFModel, make_psf, psf_names
from .sample import (
    PAPER_SIGMA_UM,
    Detector,
    Drift,
    Emitter,
    EmitterState,
    Sample,
    background_for_snr,
    in_focus_snr,
)
from .scenarios import Scenario, make_scenario, scenario_names
from .server import EmulatorServer, serve_microscope

__all__ = [
    "PAPER_SIGMA_UM", "PSF_PRESETS", "ByteEmulator", "ByteFaults", "Detector", "Drift",
    "E727Emulator", "Emitter", "EmitterState", "EmulatorAdapter", "GaussianPSF", "PSFModel",
    "EmulatorDisconnectedError", "EmulatorServer", "EmulatorTimeoutError", "FieldSpec",
    "RealClock", "SR400Emulator", "Sample", "Scenario", "SimClock", "SimulatedMicroscope",
    "background_for_snr", "coarse_positions_um", "emitter_list_csv", "in_focus_snr", "make_psf",
    "make_scenario", "psf_names", "random_field", "scenario_names", "serve_microscope",
]


def __getattr__(name: str) -> Any:
    """Import the device emulators on first use (they live in their own modules)."""
    if name == "E727Emulator":
        from .e727 import E727Emulator

        return E727Emulator
    if name == "SR400Emulator":
        from .sr400 import SR400Emulator

        return SR400Emulator
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
