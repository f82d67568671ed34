"""Discover emitters in a region: a coarse 2D confocal scan, then candidates from the map.

:func:`coarse_scan` counts one dwell at every pixel centre of the region, in boustrophedon
order (:func:`~find_plugin.core.survey.scan.scan_path`), through the same Stage/Counter
interfaces and safety layer as every other loop: a :class:`~.safety.SafeStage` whose bounding
box is the scanned cells (at the scan plane) and whose step cap is the pixel pitch, so a scan
never moves by more than one pixel at a time, and a :class:`~.safety.SafeCounter` (a detector
overload stops the scan, halted). :func:`discover` runs the scan and
:func:`~find_plugin.core.survey.candidates.find_candidates` on the map (a matched filter with an
exact shot-noise threshold on the background measured in the map itself; candidates closer than
``min_separation_sigmas`` merged and flagged ``close_pair``; candidates cut by the region's edge
kept and flagged ``edge``), and returns them as emitter targets in survey order, with the time
the scan passed each one (for drift following, see :mod:`.survey_state`). It can write the map
(``.npz``) and the candidate list (an emitter list CSV with the coarse rate and the flags) that
:func:`~find_plugin.reports.write_survey_report` reads.

Survey order: bands of ``band_um`` along y, from the last scanned band back to the first, each
band snaked along x; so the survey starts where the scan ended, on the freshest positions.

Positions in µm, rates in counts/s, times in s.
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core import Calibration
from ..core.survey.candidates import Candidate, Discovery, find_candidates
from ..core.survey.scan import scan_grid
from ..instruments.interfaces import Counter, Stage
from ..io.checked import atomic_path, write_atomic
from ..io.map_stream import MapSpool
from . import columns as C
from .emitters import EmitterTarget
from .options import DiscoverOptions
from .safety import SafeCounter, SafeStage, halt_quietly

log = logging.getLogger(__name__)

#: the map's key saying whether the scan was complete (False: stopped, only the rows reached)
MAP_COMPLETE = "complete"


@dataclass
class CoarseScan:
    """A coarse map: ``image_cps`` (ny, nx) counts/s at (``x_um[i]``, ``y_um[j]``) µm on the
    plane ``z_um``, NaN where not scanned; ``times_s`` (ny, nx) when each pixel was counted
    (s from ``start_time_s``, NaN where not scanned); ``start_time_s`` the clock time (s) the
    first pixel was counted at; ``scan_time_s`` the scan's duration (s); ``complete`` False when
    stopped early."""

    image_cps: np.ndarray
    x_um: np.ndarray
    y_um: np.ndarray
    z_um: float
    dwell_s: float
    times_s: np.ndarray
    start_time_s: float
    scan_time_s: float
    complete: bool

    @property
    def pixel_um(self) -> tuple[float, float]:
        """Get the pixel pitch (px, py) in µm."""
        return (float(self.x_um[1] - self.x_um[0]) if self.x_um.size > 1 else math.nan,
                float(self.y_um[1] - self.y_um[0]) if self.y_um.size > 1 else math.nan)


@dataclass
class DiscoveryResult:
    """A discovery: the ``scan``, the core ``discovery`` (None when the scan was stopped), and
    its candidates as ``targets`` in survey order (``candidates`` aligned with them),
    ``listed_times_s`` (name -> clock time, s, the scan passed the candidate's peak pixel), and
    the files written (None if not asked for)."""

    scan: CoarseScan
    discovery: Discovery | None
    targets: list[EmitterTarget] = field(default_factory=list)
    candidates: list[Candidate] = field(default_factory=list)
    listed_times_s: dict[str, float] = field(default_factory=dict)
    map_path: Path | None = None
    candidates_path: Path | None = None

    @property
    def stopped(self) -> bool:
        """Get whether the scan was stopped before it was complete."""
        return not self.scan.complete

    def summary(self) -> str:
        """Return a one-line human summary."""
        s = self.scan
        ny, nx = s.image_cps.shape
        head = f"coarse scan {nx} x {ny} pixels in {s.scan_time_s:.1f} s"
        if self.discovery is None:
            return head + " (stopped: no discovery)"
        d = self.discovery
        edge = sum(c.edge for c in self.candidates)
        pairs = sum(c.close_pair for c in self.candidates)
        return (f"{head}: {len(self.targets)} candidates ({edge} at the edge, {pairs} close "
                f"pairs), background {d.background_cps:.4g} counts/s, threshold "
                f"{d.threshold_snr:.2f} sd")


def coarse_scan(
    stage: Stage,
    counter: Counter,
    options: DiscoverOptions,
    arrays_for: Callable[[tuple[int, int]], tuple[np.ndarray, np.ndarray]] | None = None,
) -> CoarseScan:
    """Scan ``options.region_um`` = (X0, Y0, X1, Y1) µm at the plane ``z_um`` (default: the
    stage's current z target) with ``pixel_um`` pixels (µm, scalar or (px, py)), one
    ``dwell_s`` (s) count each; see the module docstring and :class:`~.options.DiscoverOptions`.
    ``on_line(j, y_um, rates_cps)`` is called after each row with its rates in increasing x.
    Raises ValueError naming the field for a pixel too coarse or a region outside the travel,
    before any motion; a detector overload halts and propagates. ``arrays_for(shape)`` returns
    the (image, times) arrays to fill (NaN; e.g. memory maps on disk,
    :class:`~find_plugin.io.map_stream.MapSpool`); the pixels are visited row by row, nothing
    of the region's size is made in memory beyond them. A stopped scan keeps only the rows it
    reached (``complete`` False).
    """
    o = options
    should_stop, settle_timeout_s = o.should_stop, o.settle_timeout_s
    x0, y0, x1, y1 = o.region_um
    dwell = o.dwell_s
    shape, x, y = scan_grid(x0, y0, x1, y1, o.pixel_um)
    pitch = np.array([x[1] - x[0] if x.size > 1 else 0.0, y[1] - y[0] if y.size > 1 else 0.0])
    if shape[0] < 2 or shape[1] < 2:
        raise ValueError(f"pixel_um {o.pixel_um!r} is too coarse for the region: at least 2 x "
                         f"2 pixels needed, got {shape[1]} x {shape[0]}")
    transit = SafeStage(stage, max_step_um=o.transit_step_um)
    z = float(transit.target_um()[2]) if o.z_um is None else o.z_um
    _check_inside_travel(transit, x, y, z)
    safe_counter = SafeCounter(counter, o.max_rate_cps)
    now = o.now()
    ny, nx = shape
    if arrays_for is not None:
        image, times = arrays_for(shape)
    else:
        image, times = np.full(shape, np.nan), np.full(shape, np.nan)
    first = np.array([x[0], y[0], z])
    if not transit.travel_to_um(first, should_stop, settle_timeout_s):
        halt_quietly(transit)
        return CoarseScan(image[:0], x, y[:0], z, dwell, times[:0], now(), 0.0, False)
    scan = SafeStage(transit, first, np.array([x[-1], y[-1], z]),
                     float(np.max(pitch)) * (1.0 + 1e-9), safe_position_um=first)
    t_start = now()
    try:
        rows, complete = _scan_rows(scan, safe_counter, o, (x, y, z), image, times, now,
                                    t_start)
    except BaseException:
        halt_quietly(scan)
        raise
    if not complete:  # keep only what was scanned
        image, times, y = image[:rows], times[:rows], y[:rows]
    duration = now() - t_start
    log.info("coarse scan of %s µm at z %.3f µm: %d x %d pixels in %.1f s%s",
             [x0, y0, x1, y1], z, nx, ny, duration, "" if complete else " (stopped)")
    return CoarseScan(image, x, y, z, dwell, times, t_start, duration, complete)


def _check_inside_travel(stage: SafeStage, x: np.ndarray, y: np.ndarray, z: float) -> None:
    """ValueError naming the region's edge (or z) outside the stage's travel."""
    lower, upper = stage.travel_lower_um, stage.travel_upper_um
    for name, value, k in (("X0", x[0], 0), ("X1", x[-1], 0), ("Y0", y[0], 1),
                           ("Y1", y[-1], 1), ("z", z, 2)):
        if not lower[k] <= value <= upper[k]:
            raise ValueError(f"region {name} = {value:.6g} µm is outside the travel "
                             f"[{lower[k]:g}, {upper[k]:g}] µm")


def _scan_rows(scan: SafeStage, counter: SafeCounter, o: DiscoverOptions, grid: tuple,
               image: np.ndarray, times: np.ndarray, now: Callable[[], float],
               t_start: float) -> tuple[int, bool]:
    """Count every pixel of the grid (x, y, z) row by row, snaking along x, into ``image``
    (counts/s) and ``times`` (s since ``t_start``); return the rows reached and whether all
    were scanned (a stop halts the stage)."""
    x, y, z = grid
    ny, nx = image.shape
    for j in range(ny):
        columns = range(nx) if j % 2 == 0 else range(nx - 1, -1, -1)
        for k, i in enumerate(columns):
            if o.should_stop() or not scan.travel_to_um((x[i], y[j], z), o.should_stop,
                                                        o.settle_timeout_s):
                halt_quietly(scan)
                return j + (k > 0), False  # a row begun counts as reached
            t = now()
            image[j, i] = counter.rate_cps(o.dwell_s)
            times[j, i] = 0.5 * (t + now()) - t_start
        if o.on_line is not None:
            o.on_line(j, float(y[j]), np.array(image[j]))
    return ny, True


def survey_order(positions_um: np.ndarray, times_s: np.ndarray, band_um: float = 2.0
                 ) -> np.ndarray:
    """Return the survey order of candidates at ``positions_um`` (n, 2) µm scanned at
    ``times_s`` (n,): bands of ``band_um`` along y, the latest scanned band first, each band
    snaked along x (see the module docstring)."""
    pos = np.asarray(positions_um, dtype=float).reshape(-1, 2)
    t = np.asarray(times_s, dtype=float).reshape(-1)
    if not pos.shape[0]:
        return np.zeros(0, dtype=int)
    if not band_um > 0:
        raise ValueError(f"band_um must be > 0 µm, got {band_um!r}")
    band = np.floor((pos[:, 1] - pos[:, 1].min()) / band_um).astype(int)
    # the band scanned last first: order bands by their latest time
    latest = {b: float(np.nanmax(t[band == b])) for b in np.unique(band)}
    bands = sorted(latest, key=lambda b: -latest[b])
    order: list[int] = []
    for rank, b in enumerate(bands):
        members = np.flatnonzero(band == b)
        xs = pos[members, 0]
        members = members[np.argsort(-xs if rank % 2 == 0 else xs, kind="stable")]
        order.extend(int(m) for m in members)
    return np.asarray(order, dtype=int)


def discover(stage: Stage, counter: Counter, calibration: Calibration,
             options: DiscoverOptions) -> DiscoveryResult:
    """Scan ``options.region_um`` (X0, Y0, X1, Y1 µm) and find the emitter candidates in it.

    The scan is :func:`coarse_scan` (``z_um``, ``pixel_um``, ``dwell_s``, ...); the detection is
    :func:`find_candidates` with the calibration's lateral PSF sigmas, ``background_cps`` (None:
    measured in the map), ``false_alarms_per_map`` and ``min_separation_sigmas``. Candidates
    are named ``<name_prefix><number>`` in survey order (:func:`survey_order` with
    ``band_um``). The map and the candidate list are written to ``map_path`` / ``candidates_path``
    when given (also for a stopped scan: the map, with NaN where not scanned). With a
    ``map_path`` the map is spooled to disk and the search reads it one tile at a time, so
    neither needs memory of the region's size.
    """
    map_path = options.map_path
    with contextlib.ExitStack() as spool:
        def on_disk(shape):  # the map's arrays on disk beside the map (bounded memory)
            arrays = spool.enter_context(MapSpool(map_path, shape)).arrays
            return arrays["image"], arrays["times"]

        scan = coarse_scan(stage, counter, options,
                           arrays_for=on_disk if map_path is not None else None)
        result = DiscoveryResult(scan, None)
        if map_path is not None:
            result.map_path = write_map(map_path, scan)
        if scan.complete:  # read a tile at a time, from the spool's files while they exist
            result.discovery = find_candidates(
                scan.image_cps, scan.x_um, scan.y_um, dwell_s=scan.dwell_s,
                sigma_um=calibration.sigma[:2], background_cps=options.background_cps,
                false_alarms_per_map=options.false_alarms_per_map,
                min_separation_sigmas=options.min_separation_sigmas)
    if not scan.complete:
        log.info("discovery: %s", result.summary())
        return result
    found = result.discovery
    cands = list(found.candidates)
    t_peak = np.array([scan.times_s[c.pixel] for c in cands]) if cands else np.zeros(0)
    order = survey_order(np.array([[c.x_um, c.y_um] for c in cands]).reshape(-1, 2), t_peak,
                         options.band_um)
    width = max(3, len(str(len(cands))))
    for rank, k in enumerate(order, start=1):
        c = cands[k]
        name = f"{options.name_prefix}{rank:0{width}d}"
        result.targets.append(EmitterTarget(name, (c.x_um, c.y_um, scan.z_um), rank,
                                            close_pair=bool(c.close_pair)))
        result.candidates.append(c)
        result.listed_times_s[name] = scan.start_time_s + float(t_peak[k])
    if options.candidates_path is not None:
        result.candidates_path = write_candidates(options.candidates_path, result)
    log.info("discovery: %s", result.summary())
    return result


def write_map(path: str | Path, scan: CoarseScan) -> Path:
    """Write the coarse map as ``.npz`` (see :mod:`.columns`: image, axes, scan time, plane,
    dwell, pixel times; :data:`MAP_COMPLETE` False for a stopped scan, which holds only the rows
    it reached) whole or not at all, and return its path."""
    path = Path(path)
    with atomic_path(path) as tmp, tmp.open("wb") as fh:  # whole or not at all
        np.savez(fh, **{C.MAP_IMAGE: scan.image_cps, C.MAP_X: scan.x_um, C.MAP_Y: scan.y_um,
                        C.MAP_SCAN_TIME: np.float64(scan.scan_time_s),
                        C.MAP_Z: np.float64(scan.z_um), C.MAP_DWELL: np.float64(scan.dwell_s),
                        C.MAP_TIMES: scan.times_s, MAP_COMPLETE: np.bool_(scan.complete)})
    return path


def write_candidates(path: str | Path, result: DiscoveryResult) -> Path:
    """Write the candidates as an emitter list (:data:`~.columns.CANDIDATE_COLUMNS`: name,
    x/y/z µm, coarse rate counts/s, edge and close-pair flags 0/1, significance, position
    errors µm, scan time s from the scan start) and return its path."""
    path = Path(path)
    start = result.scan.start_time_s
    lines = [",".join(C.CANDIDATE_COLUMNS)]
    for t, c in zip(result.targets, result.candidates, strict=True):
        x, y, z = t.position_um
        lines.append(
            f"{t.name},{x:.6f},{y:.6f},{z:.6f},{c.rate_cps:.6g},{int(c.edge)},"
            f"{int(c.close_pair)},{c.significance:.4g},{c.x_err_um:.4g},{c.y_err_um:.4g},"
            f"{result.listed_times_s[t.name] - start:.6g}")
    return write_atomic(path, "\n".join(lines) + "\n")  # whole or not at all
