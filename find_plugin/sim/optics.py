"""PSF models of the simulated confocal microscope: the interface, the Gaussian and the presets.

A :class:`PSFModel` gives the relative intensity collected from an emitter with the focus at an
offset (µm) from the emitter's nominal position, normalised so that its own maximum is 1, and
what a calibration of it would find (its peak's offset, the sigma of a Gaussian fitted around
the peak). :class:`GaussianPSF` is the simulator's default model (the paper's); the realistic
ones are :class:`~find_plugin.sim.vectorial.VectorialConfocalPSF` (vectorial, with refractive
index mismatch, cover glass and depth; the optional extra ``psf``), built by name from
:data:`PSF_PRESETS` with :func:`make_psf`. docs/psf.md describes the presets and the cache.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np

from ..core.calibration import PAPER_SIGMA_UM
from .vectorial import INSTALL_HINT, PSFUnavailable, VectorialConfocalPSF

__all__ = ["DEFAULT_PSF", "INSTALL_HINT", "PSF_PRESETS", "GaussianPSF", "PSFModel",
           "PSFUnavailable", "VectorialConfocalPSF", "make_psf", "psf_description",
           "psf_names", "resolve_psf"]


@runtime_checkable
class PSFModel(Protocol):
    """A confocal PSF shared by the emitters of a :class:`~find_plugin.sim.sample.Sample`.

    ``weights(offset_um)``: (K, 3) offsets (µm) of the focus from the emitter's nominal
    position -> (K,) relative intensity, 1 at the PSF's maximum, 0 far away.
    ``peak_offset_um`` (3,): where that maximum lies relative to the nominal position (the
    focal shift). ``fitted_sigma_um`` (3,): per-axis sigma of a least-squares 3D Gaussian fit
    around the peak (what a careful calibration finds). ``name``, ``description``: labels.
    Optional: ``lateral_reach_um`` (the weight is 0 beyond this lateral distance; the sample's
    grid index uses it) and ``fitted_centre_um`` (the fitted Gaussian's centre).
    """

    name: str
    description: str
    peak_offset_um: np.ndarray
    fitted_sigma_um: np.ndarray

    def weights(self, offset_um: np.ndarray) -> np.ndarray:
        """Return the (K,) relative intensity for (K, 3) focus offsets in µm."""
        ...


class GaussianPSF:
    """The Gaussian PSF ``exp(-|offset / sigma|^2 / 2)`` with per-axis ``sigma_um`` (µm)."""

    #: weights below this are reported as reaching no further (the sample's CUTOFF)
    CUTOFF = 1e-12

    def __init__(self, sigma_um=PAPER_SIGMA_UM, name: str = "gaussian",
                 description: str = "") -> None:
        sigma = np.asarray(sigma_um, dtype=float).reshape(-1)
        if sigma.shape != (3,) or not np.all(np.isfinite(sigma)) or np.any(sigma <= 0):
            raise ValueError(f"sigma_um must be 3 numbers > 0 (x, y, z), got {sigma_um!r}")
        self.sigma_um = sigma
        self._inv = 1.0 / sigma
        self.name = name
        self.description = description or (
            "Gaussian PSF, sigma " + ", ".join(f"{v:g}" for v in sigma) + " µm")
        self.peak_offset_um = np.zeros(3)
        self.fitted_sigma_um = sigma.copy()
        self.fitted_centre_um = np.zeros(3)
        self.lateral_reach_um = math.sqrt(2.0 * math.log(1.0 / self.CUTOFF)) * float(
            sigma[:2].max())

    def weights(self, offset_um: np.ndarray) -> np.ndarray:
        """Return exp(-|offset / sigma|^2 / 2) for (K, 3) offsets in µm."""
        u = np.asarray(offset_um, dtype=float).reshape(-1, 3) * self._inv
        return np.exp(-0.5 * (u * u).sum(axis=1))

    def __repr__(self) -> str:
        return f"<GaussianPSF {self.description}>"


DEFAULT_PSF = "gaussian"
_AIR = {"immersion_index": 1.0, "sample_index": 1.0}


def _presets() -> dict[str, dict]:
    presets: dict[str, dict] = {DEFAULT_PSF: {}}
    for na in (0.8, 0.95):
        presets[f"air-{na:g}"] = {"na": na, **_AIR}
    for na in (1.3, 1.4, 1.45):
        for depth in (0, 5, 10, 20):
            presets[f"oil-{na:g}-water-{depth}um"] = {
                "na": na, "immersion_index": 1.515, "sample_index": 1.33, "depth_um": depth}
    for delta in (-40, -20, 20, 40):
        presets[f"air-0.95-cover{delta:+d}um"] = {"na": 0.95, **_AIR,
                                                  "cover_thickness_um": 170.0 + delta}
    return presets


#: name -> the :class:`~find_plugin.sim.vectorial.VectorialConfocalPSF` parameters of a preset
#: ({} for "gaussian": the scenario's own Gaussian). Unlisted parameters take their defaults:
#: cover glass n 1.515, 170 µm thick (the design), excitation 532 nm, emission 700 nm (NV
#: centres), a 1 Airy unit pinhole, emitter at the cover glass (depth 0).
PSF_PRESETS: dict[str, dict] = _presets()


def psf_names() -> list[str]:
    """Return the preset names accepted by :func:`make_psf` ("gaussian" first)."""
    return list(PSF_PRESETS)


def psf_description(name: str) -> str:
    """Return one line describing preset ``name``."""
    p = _preset(name)
    if not p:
        return "the scenario's own Gaussian PSF (the default, the tests' model)"
    if p["sample_index"] == 1.0:
        cover = p.get("cover_thickness_um", 170.0)
        through = (f" through a {cover:g} µm cover glass (design 170 µm)" if cover != 170.0
                   else " (aberration-free)")
        what = f"air objective NA {p['na']:g}{through}, emitter on the glass in air"
    else:
        what = (f"oil objective NA {p['na']:g} (n 1.515) into water (n 1.33), emitter "
                f"{p['depth_um']:g} µm below the cover glass")
    return f"vectorial confocal PSF: {what}; 532/700 nm, 1 AU pinhole"


def _preset(name: str) -> dict:
    try:
        return PSF_PRESETS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown PSF {name!r}; choose one of "
                         f"{', '.join(PSF_PRESETS)}") from None


def make_psf(name: str = DEFAULT_PSF, sigma_um=PAPER_SIGMA_UM) -> PSFModel:
    """Return the PSF preset ``name``: "gaussian" is a :class:`GaussianPSF` of ``sigma_um``
    (µm), the others a :class:`VectorialConfocalPSF` (computed once, then read from the
    cache; :class:`PSFUnavailable` naming ``pip install "find-plugin[psf]"`` without the
    library). ValueError listing the names for an unknown one."""
    params = _preset(name)
    if not params:
        return GaussianPSF(sigma_um)
    try:
        return VectorialConfocalPSF(**params, name=name, description=psf_description(name))
    except PSFUnavailable:
        raise PSFUnavailable(f"the PSF {name!r} needs the psfmodels library, which is not "
                             f"installed: {INSTALL_HINT}") from None


def resolve_psf(psf: str | PSFModel | None) -> PSFModel | None:
    """Return the model for ``psf`` (a preset name or a model), None for "gaussian" or None
    (each emitter keeps its own Gaussian)."""
    if psf is None or (isinstance(psf, str) and _preset(psf) == {}):
        return None
    if isinstance(psf, str):
        return make_psf(psf)
    if not isinstance(psf, PSFModel):
        raise ValueError(f"psf must be a preset name or a PSF model, got {psf!r}")
    return psf
