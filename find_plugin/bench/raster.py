"""Raster + fit refocus on hardware (the Qudi-style baseline), through any Stage and Counter.

An XY raster of ``n_xy`` x ``n_xy`` pixels over ``span_xy_um`` (full width) around the start at
the start's z, a least-squares 2D Gaussian fit, a move there, a Z line of ``n_z`` pixels over
``span_z_um``, a 1D Gaussian fit, and a move there. A line is scanned as a confocal scanner
does it: the stage settles at the line's first pixel, then steps pixel by pixel and counts
``repeats`` x ``dwell_s`` at each without waiting for on-target (the pixel time is the dwell,
as with a pixel clock; the stage lags by its settle time constant), or, with ``settle_pixels``,
waits on target at every pixel (a step-and-settle scan, for dwells shorter than the settle);
with ``back_scan`` every line is scanned back once more (counted, not used), as Qudi's confocal
scanner does. A fit
whose centre leaves the scanned range falls back to the brightest pixel. Moves go through the
safety layer (the bounding box and step cap of :class:`~find_plugin.loops.safety.SafeStage`).
Positions in µm, rates in counts/s, times in s.

The fits run in the normalised units of the calibration the method is given
(:func:`~find_plugin.bench.baselines.fit_gaussian_2d`, :func:`~find_plugin.core.fitting.
fit_gaussian_line`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core import Calibration
from ..core.fitting import fit_gaussian_line
from ..loops.safety import SafeStage
from .baselines import fit_gaussian_2d


@dataclass(frozen=True)
class RasterConfig:
    """A raster refocus: pixels per line, full spans (µm), counts per pixel, back scan."""

    n_xy: int = 16
    span_xy_um: float = 1.0
    n_z: int = 16
    span_z_um: float = 1.0
    repeats: int = 1
    back_scan: bool = True
    dwell_xy_s: float | None = None  # None: the calibration's dwell
    dwell_z_s: float | None = None
    settle_pixels: bool = False  # step and settle at every pixel (a scan faster than the stage)

    @property
    def measurements(self) -> int:
        """Get the pixels measured (the back scan is not counted: its data are not used)."""
        return (self.n_xy * self.n_xy + self.n_z) * self.repeats


#: Qudi's confocal optimizer defaults: 16 x 16 XY over 1 µm, a 16-point Z line over 1 µm, its
#: example NI configuration's 50 pixels/s in XY and 10 in Z, and a back scan on every line.
QUDI_DEFAULTS = RasterConfig(16, 1.0, 16, 1.0, 1, True, 1 / 50, 1 / 10, False)


def raster_refocus(stage: SafeStage, counter, calibration: Calibration, config: RasterConfig,
                   on_checkpoint: Callable[[int, np.ndarray], object] | None = None,
                   settle_timeout_s: float = 1.0) -> np.ndarray:
    """Run one raster refocus from the stage's target; return the final position (µm).

    ``on_checkpoint(measurements, position_um)`` is called at the start, after the XY fit and
    after the Z fit.
    """
    start = np.asarray(stage.target_um(), dtype=float)
    sigma = calibration.sigma
    if on_checkpoint is not None:
        on_checkpoint(0, start)
    dwell_xy = config.dwell_xy_s or calibration.dwell_s
    dwell_z = config.dwell_z_s or calibration.dwell_s
    gx = np.linspace(-config.span_xy_um / 2, config.span_xy_um / 2, config.n_xy)
    values = np.empty((config.n_xy, config.n_xy))
    for j, dy in enumerate(gx):
        line = [start + (dx, dy, 0.0) for dx in gx]
        values[j] = _line(stage, counter, line, dwell_xy, config, settle_timeout_s)
    px, py = np.meshgrid(gx / sigma[0], gx / sigma[1])
    xy = _locate_xy(px.ravel(), py.ravel(), values.ravel()) * sigma[:2]
    after_xy = start + np.array([xy[0], xy[1], 0.0])
    stage.travel_to_um(after_xy, None, settle_timeout_s)
    if on_checkpoint is not None:
        on_checkpoint(config.n_xy * config.n_xy * config.repeats, after_xy)
    gz = np.linspace(-config.span_z_um / 2, config.span_z_um / 2, config.n_z)
    line = [after_xy + (0.0, 0.0, dz) for dz in gz]
    v_z = _line(stage, counter, line, dwell_z, config, settle_timeout_s)
    dz = _locate_z(gz / sigma[2], v_z) * sigma[2]
    final = after_xy + np.array([0.0, 0.0, dz])
    stage.travel_to_um(final, None, settle_timeout_s)
    if on_checkpoint is not None:
        on_checkpoint(config.measurements, final)
    return final


def _line(stage: SafeStage, counter, points, dwell_s: float, config: RasterConfig,
          settle_timeout_s: float) -> np.ndarray:
    """Measure one line (pixel by pixel), then scan it back if asked; return the forward
    rates (counts/s)."""
    stage.travel_to_um(points[0], None, settle_timeout_s)
    out = np.empty(len(points))
    for k, p in enumerate(points):
        _step(stage, p, config.settle_pixels, settle_timeout_s)
        out[k] = np.mean([counter.rate_cps(dwell_s) for _ in range(config.repeats)])
    if config.back_scan:
        for p in points[::-1]:
            _step(stage, p, config.settle_pixels, settle_timeout_s)
            counter.rate_cps(dwell_s)
    return out


def _step(stage: SafeStage, p, settle: bool, settle_timeout_s: float) -> None:
    if settle:
        stage.travel_to_um(p, None, settle_timeout_s)
    else:
        stage.move_to_um(p)


def _locate_xy(px: np.ndarray, py: np.ndarray, v: np.ndarray) -> np.ndarray:
    theta = fit_gaussian_2d(px, py, v[None, :])[0]
    inside = (px.min() <= theta[1] <= px.max()) and (py.min() <= theta[2] <= py.max())
    if inside and theta[0] > 0:
        return theta[1:3]
    k = int(np.argmax(v))
    return np.array([px[k], py[k]])


def _locate_z(gz: np.ndarray, v: np.ndarray) -> float:
    fit = fit_gaussian_line(gz, v)
    c = float(fit.centre[0])
    if gz.min() <= c <= gz.max() and float(fit.amplitude[0]) > 0:
        return c
    return float(gz[int(np.argmax(v))])
