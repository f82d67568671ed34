"""Coarse 2D scans: the boustrophedon pixel order over a region, and back to an image (µm)."""

from __future__ import annotations

import numpy as np

from .. import _validate

# -- the scan --------------------------------------------------------------------------------


def scan_path(
    x0: float, y0: float, x1: float, y1: float, pixel_um
) -> tuple[np.ndarray, tuple[int, int], np.ndarray, np.ndarray]:
    """Return the boustrophedon pixel order covering the region [x0, x1] x [y0, y1] (µm).

    ``pixel_um`` is the pixel pitch in µm, a scalar or ``(px, py)``. The region is covered by
    ``nx = ceil((x1 - x0) / px)`` by ``ny`` pixel cells centred on the region (the cells overhang
    it by less than one pixel when the size is not a multiple of the pitch).

    Returns ``(points_um, shape, x_um, y_um)``: ``points_um`` (nx*ny, 2) are the pixel centres
    (x, y) in acquisition order, row by row from y0 to y1, even rows from x0 to x1 and odd rows
    back; ``shape = (ny, nx)``; ``x_um`` (nx,) and ``y_um`` (ny,) are the increasing centre
    coordinates, so that ``image[j, i]`` is the pixel at ``(x_um[i], y_um[j])``. Use
    :func:`image_from_scan` to put values recorded along ``points_um`` into such an image.
    """
    lo = np.array([x0, y0], dtype=float)
    hi = np.array([x1, y1], dtype=float)
    for name, value in (("x0", x0), ("y0", y0), ("x1", x1), ("y1", y1)):
        if not np.isfinite(float(value)):
            raise ValueError(f"{name} must be finite, got {value!r}")
    if not hi[0] > lo[0]:
        raise ValueError(f"x1 must be > x0, got x0={x0!r}, x1={x1!r}")
    if not hi[1] > lo[1]:
        raise ValueError(f"y1 must be > y0, got y0={y0!r}, y1={y1!r}")
    pitch = _pixel_pair(pixel_um)
    n = np.maximum(1, np.ceil((hi - lo) / pitch - 1e-9)).astype(int)
    centre = (lo + hi) / 2.0
    x_um = centre[0] + (np.arange(n[0]) - (n[0] - 1) / 2.0) * pitch[0]
    y_um = centre[1] + (np.arange(n[1]) - (n[1] - 1) / 2.0) * pitch[1]
    order = _boustrophedon_index(n[1], n[0])
    jj, ii = np.divmod(order, n[0])
    points = np.column_stack([x_um[ii], y_um[jj]])
    return points, (int(n[1]), int(n[0])), x_um, y_um


def scan_grid(x0: float, y0: float, x1: float, y1: float, pixel_um
              ) -> tuple[tuple[int, int], np.ndarray, np.ndarray]:
    """Return ``(shape, x_um, y_um)`` of :func:`scan_path` without the pixel order (nothing
    of the region's size is made: the centres of a row and a column only)."""
    for name, value in (("x0", x0), ("y0", y0), ("x1", x1), ("y1", y1)):
        if not np.isfinite(float(value)):
            raise ValueError(f"{name} must be finite, got {value!r}")
    lo = np.array([x0, y0], dtype=float)
    hi = np.array([x1, y1], dtype=float)
    if not (hi[0] > lo[0] and hi[1] > lo[1]):
        raise ValueError(f"need x0 < x1 and y0 < y1, got {(x0, y0, x1, y1)!r}")
    pitch = _pixel_pair(pixel_um)
    n = np.maximum(1, np.ceil((hi - lo) / pitch - 1e-9)).astype(int)
    centre = (lo + hi) / 2.0
    x_um = centre[0] + (np.arange(n[0]) - (n[0] - 1) / 2.0) * pitch[0]
    y_um = centre[1] + (np.arange(n[1]) - (n[1] - 1) / 2.0) * pitch[1]
    return (int(n[1]), int(n[0])), x_um, y_um


#: time per pixel beyond its dwell (s): the one-pixel move, its settling and the count's
#: round trip (an allowance; see README "Survey options" for what a scan measured)
PIXEL_OVERHEAD_S = 3e-3
#: bytes per pixel of the map on disk and in memory: the rate and the time, float64 each
MAP_BYTES_PER_PIXEL = 16


def scan_cost(x0: float, y0: float, x1: float, y1: float, pixel_um, dwell_s: float,
              overhead_s: float = PIXEL_OVERHEAD_S) -> tuple[tuple[int, int], float, int]:
    """Return ``(shape, seconds, map_bytes)`` a coarse scan of the region costs: ``shape`` (ny,
    nx) pixels, the estimated time (s: dwell plus ``overhead_s`` per pixel) and the map's
    size (bytes). Nothing of the region's size is made."""
    shape, _, _ = scan_grid(x0, y0, x1, y1, pixel_um)
    pixels = shape[0] * shape[1]
    return shape, pixels * (float(dwell_s) + float(overhead_s)), pixels * MAP_BYTES_PER_PIXEL


def image_from_scan(values, shape: tuple[int, int]) -> np.ndarray:
    """Return the (ny, nx) image of ``values`` recorded in :func:`scan_path` order."""
    ny, nx = (int(s) for s in shape)
    if ny < 1 or nx < 1:
        raise ValueError(f"shape must be two positive sizes, got {shape!r}")
    vals = np.asarray(values)
    if vals.shape != (ny * nx,):
        raise ValueError(f"values must have shape ({ny * nx},) for shape {shape}, got {vals.shape}")
    image = np.empty(ny * nx, dtype=vals.dtype)
    image[_boustrophedon_index(ny, nx)] = vals
    return image.reshape(ny, nx)


def _boustrophedon_index(ny: int, nx: int) -> np.ndarray:
    """Flat (row-major) pixel index in acquisition order."""
    idx = np.arange(ny * nx).reshape(ny, nx)
    idx[1::2] = idx[1::2, ::-1]
    return idx.ravel()


def _pixel_pair(pixel_um) -> np.ndarray:
    pitch = _validate.positive("pixel_um", pixel_um)
    if pitch.ndim == 0:
        pitch = np.array([pitch, pitch])
    if pitch.shape != (2,):
        raise ValueError(f"pixel_um must be a scalar or (px, py), got {pixel_um!r}")
    return pitch.astype(float)
