"""Find emitter candidates in a coarse 2D confocal map (step-and-dwell, one z plane).

Physical units throughout: positions in µm, rates in counts/s, times in s.

Model. Pixel (j, i) is measured with the focus parked at its centre (x_i, y_j) for ``dwell_s``;
its count is Poisson with mean ``b + sum_k A_k g(x_i - x_k, y_j - y_k)``, where ``b`` is the
background (scatter + dark counts) per dwell, ``A_k`` an emitter's peak counts at this plane and
``g`` the lateral Gaussian PSF with widths ``sigma_um = (sigma_x, sigma_y)``.

Detection.

1. The counts are correlated with a matched filter: the PSF averaged over a pixel cell (the
   emitter may sit anywhere in the cell), sampled on the pixel grid and rounded to small integer
   weights ``0..weight_levels``. The filtered map ``S`` is then an integer sum of independent
   Poisson counts, and under "background only" its distribution is computed exactly (a compound
   Poisson distribution, by Panjer's recursion) for the kernel and for every way the region's
   border truncates it.
2. A pixel is above threshold when ``P(S >= S_observed | background) <= false_alarms_per_map /
   n_pixels``. Every false candidate needs a background pixel above threshold, so the expected
   number of false detections per map is at most ``false_alarms_per_map`` (if the background is
   right; an estimated background has a relative error of about ``1/sqrt(n_pixels * b)``, which
   is ignored).
3. Local maxima of ``S`` above threshold (one per plateau) are refined to sub-pixel positions by
   a Poisson maximum-likelihood fit of ``b + A g`` on the raw counts (fixed sigma), which also
   gives the peak rate above background and its Cramér-Rao position error. Candidates a few
   sigma apart are refitted with their neighbours' fitted PSFs held fixed.
3a. Residual pass (``passes=2``): maxima of the filtered map minus the fitted PSFs, tested
   against shot noise plus ``model_error`` of the fitted light, find a faint emitter on a bright
   neighbour's flank. Split test (``split=True``): a peak that two PSFs fit better than one
   (likelihood ratio, chi-square(3) at ``false_alarms_per_map / n_candidates`` and at least the
   detection threshold squared), with the two at
   least ``split_min_sigmas`` apart, becomes two candidates: pairs 3-6 sigma apart often make a
   single peak in a coarse map. These two tests are approximate (Gaussian shot noise, the
   asymptotic likelihood-ratio law) and assume the PSF is Gaussian to ~10 %; the exact bound of
   step 2 covers the peaks of step 3 only. ``passes=1, split=False`` gives step 3 alone.
4. Candidates closer than ``min_separation_sigmas`` (normalised lateral distance) are merged into
   the brighter one, flagged ``close_pair``. A survey focuses each candidate with FiND, whose
   capture range (~3 sigma) would take two starts that close to the same emitter, and a focus on
   either collects light from both; one start, marked as a possible double, serves it better than
   two. ``nearest_sigmas`` tells how far the next kept candidate is, for pairs resolved but close.
   Emitters closer than ~1.5-2 sigma usually make one peak that passes as a single emitter
   (one candidate, not flagged): a coarse map cannot tell them apart.
5. A candidate within ``max(sigma, pixel)`` of the scanned region's border is kept with
   ``edge=True`` (part of its PSF may lie outside the map: the rate and position are less sure).

Memory. A map larger than ``tile_pixels`` is searched in tiles (:mod:`.tiled_search`): blocks of
at most ``tile_pixels`` pixels, each a core plus a margin of ~20 sigma and the filter's
half-width, read one at a time (from a memory map, only that block), so the search needs one
block's arrays whatever the map's size. The whole map's statistics stay the whole map's: the
null model depends only on the map's shape, the background ``b`` and ``n_pixels``, and is
computed for the whole map once (per kernel truncation, not per pixel); an estimated background
is the mean outside the emitter mask over the whole map, summed in streaming passes over the
tiles (a per-tile background would bias the thresholds of a tile crowded with emitters); the
split test's threshold counts the whole map's candidates (a second pass). A candidate belongs to
the tile whose core holds its peak pixel. A map of at most ``tile_pixels`` pixels is one tile
and gives exactly the whole-map search; on a larger one the candidates are the same, their
positions within ~0.01 pixel: a refit's neighbours are refitted in raster order with their
neighbours held fixed, and that chain of crowded neighbours can run past a margin.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from .. import _validate
from .matched_filter import (
    DEFAULT_SIGMA_XY_UM,
    _NullModel,
    _sigma_pair,
    estimate_background_tiled,
    matched_kernel,
)
from .tiled_search import _Grid, _Search, _search_tiles, _split_tiles, tile_margin_px
from .tiles import DEFAULT_TILE_PIXELS, plan_tiles

# -- results ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Candidate:
    """One emitter candidate found in a coarse map.

    - ``x_um, y_um``: the fitted position (µm); ``x_err_um, y_err_um`` its Cramér-Rao standard
      errors (µm), a floor on the listing error a drift tracker should assume.
    - ``rate_cps``: the fitted peak rate above background at the scan plane (counts/s); an
      emitter off the plane by dz is dimmed by exp(-dz^2 / 2 sigma_z^2), so this is <= I_max.
    - ``significance``: the matched-filter signal at the peak pixel in units of its background
      standard deviation, ``(S - mean_0) / sd_0``; compare with :attr:`Discovery.threshold_snr`.
    - ``edge``: within ``max(sigma, pixel)`` of the region's border.
    - ``close_pair``: another local maximum within ``min_separation_sigmas`` was merged into this
      one (a possible double emitter); ``n_merged`` counts the maxima it stands for (1 = single).
    - ``nearest_sigmas``: normalised lateral distance to the nearest other kept candidate (inf
      if none).
    - ``pixel``: (row, column) of the peak pixel in the image.
    - ``origin``: how it was found: ``"peak"`` (a local maximum of the filtered map),
      ``"residual"`` (a maximum left after brighter neighbours' PSFs were taken out) or
      ``"split"`` (one of two PSFs that fit a peak better than one; its ``significance`` is then
      the square root of that likelihood ratio for the fainter of the two).
    """

    x_um: float
    y_um: float
    rate_cps: float
    significance: float
    edge: bool
    close_pair: bool
    x_err_um: float = math.nan
    y_err_um: float = math.nan
    n_merged: int = 1
    nearest_sigmas: float = math.inf
    pixel: tuple[int, int] = (-1, -1)
    origin: str = "peak"


@dataclass(frozen=True)
class Discovery:
    """The candidates of one map, brightest first, and the numbers the detection used.

    ``background_cps`` is the background used (given, or estimated from the map);
    ``threshold_snr`` the detection threshold for an interior pixel in the units of
    :attr:`Candidate.significance`; ``pixel_false_alarm`` the per-pixel false-alarm probability
    (``false_alarms_per_map / n_pixels``). Iterating or indexing gives the candidates.
    """

    candidates: tuple[Candidate, ...]
    background_cps: float
    background_estimated: bool
    threshold_snr: float
    threshold_counts: int
    pixel_false_alarm: float
    false_alarms_per_map: float
    n_pixels: int

    def __iter__(self) -> Iterator[Candidate]:
        return iter(self.candidates)

    def __len__(self) -> int:
        return len(self.candidates)

    def __getitem__(self, index: int) -> Candidate:
        return self.candidates[index]

    def positions_um(self) -> np.ndarray:
        """Return the candidate positions (n, 2) in µm."""
        return np.array([[c.x_um, c.y_um] for c in self.candidates], dtype=float).reshape(-1, 2)


# -- the detector ----------------------------------------------------------------------------


def find_candidates(
    image_cps,
    x_um,
    y_um,
    *,
    dwell_s: float,
    sigma_um=DEFAULT_SIGMA_XY_UM,
    background_cps: float | None = None,
    false_alarms_per_map: float = 0.01,
    min_separation_sigmas: float = 2.0,
    weight_levels: int = 8,
    fit_half_width_sigmas: float = 2.0,
    passes: int = 2,
    model_error: float = 0.1,
    split: bool = True,
    split_min_sigmas: float = 2.0,
    tile_pixels: int = DEFAULT_TILE_PIXELS,
) -> Discovery:
    """Find emitter candidates in a coarse confocal map (see the module docstring).

    Parameters
    ----------
    image_cps
        (ny, nx) count rates in counts/s, ``image_cps[j, i]`` at ``(x_um[i], y_um[j])``
        (:func:`image_from_scan` builds it from scan order); a memory map is read one tile at
        a time. Rates are turned back into counts, ``round(rate * dwell_s)``, which is exact for
        a counter's rates.
    x_um, y_um
        Increasing, evenly spaced pixel-centre coordinates (µm), at least 2 each.
    dwell_s
        Counting time per pixel (s).
    sigma_um
        Lateral PSF widths (sigma_x, sigma_y) in µm, or one value for both.
    background_cps
        Background + dark rate (counts/s); None estimates it from the map
        (:func:`estimate_background`).
    false_alarms_per_map
        Bound on the expected number of background-only detections over the whole map.
    min_separation_sigmas
        Maxima closer than this normalised lateral distance are merged (``close_pair``).
    weight_levels
        Integer levels of the matched filter (8 loses < 1 % of its signal-to-noise).
    fit_half_width_sigmas
        Half-width, in sigma, of the window fitted around each peak (at least one pixel).
    passes
        Detection passes. Pass 2 (default) looks again near the candidates, in the residual
        after their fitted PSFs are taken out: a faint emitter 3-6 sigma from a bright one is
        often no local maximum of the map itself. 1 disables it.
    model_error
        Relative error of a fitted PSF assumed in the residual test (its filtered model times
        this is added in quadrature to the shot noise), so that a real PSF's departure from a
        Gaussian by up to about this fraction does not create false neighbours.
    split
        Test every candidate for two emitters in one peak: the likelihood ratio of a two-PSF
        over a one-PSF fit must pass the chi-square(3) threshold at
        ``false_alarms_per_map / n_candidates`` and, as a detection must, ``threshold_snr^2``.
    split_min_sigmas
        Least separation (normalised) of an accepted split. A PSF wider than ``sigma_um`` is
        fitted by two close components (~0.9 sigma apart for 10 % wider, ~1.3 for 20 %); the
        default 2 keeps a PSF up to ~20 % too wide from being split or flagged.
    tile_pixels
        Most pixels searched at once. A larger map is searched in tiles (:mod:`.tiles`) with a
        margin of :func:`tile_margin_px` pixels, so the memory the search needs is bounded by
        this, whatever the map's size; a map of at most this many pixels is searched whole.
    """
    image = _rate_map(image_cps, tile_pixels)
    ny, nx = image.shape
    dwell = float(_validate.positive("dwell_s", dwell_s))
    fa = float(_validate.positive("false_alarms_per_map", false_alarms_per_map))
    min_sep = float(_validate.non_negative("min_separation_sigmas", min_separation_sigmas))
    if int(passes) != passes or passes < 1:
        raise ValueError(f"passes must be an integer >= 1, got {passes!r}")
    model_error = float(_validate.non_negative("model_error", model_error))
    split_min_sigmas = float(_validate.non_negative("split_min_sigmas", split_min_sigmas))
    grid = _Grid(_grid_axis("x_um", x_um, nx), _grid_axis("y_um", y_um, ny),
                 _sigma_pair(sigma_um),
                 float(_validate.positive("fit_half_width_sigmas", fit_half_width_sigmas)))
    kernel = matched_kernel(grid.pitch, grid.sigma, weight_levels)
    tiles = plan_tiles((ny, nx), tile_margin_px(grid.pitch, grid.sigma, weight_levels,
                                                grid.fit_hw), tile_pixels)

    def read(block: tuple[slice, slice]) -> np.ndarray:  # counts of one block
        return np.rint(np.asarray(image[block], dtype=float) * dwell).astype(np.int64)

    estimated = background_cps is None
    b = (estimate_background_tiled(read, tiles, kernel, (ny, nx)) if estimated
         else float(_validate.non_negative("background_cps", background_cps)) * dwell)
    alpha = fa / (ny * nx)
    null = _NullModel(kernel, (ny, nx), b, alpha)
    search = _Search(grid, kernel, null, b, int(passes), model_error)
    found = _search_tiles(search, read, tiles)
    if split and found:
        found = _split_tiles(search, read, tiles, found, fa, split_min_sigmas)

    raw = [[f[0], f[1], f[2] / dwell, *f[3:]] for f in found]
    cands = _candidates(grid, _merge_close(raw, grid.sigma, min_sep))
    return Discovery(
        candidates=tuple(cands), background_cps=b / dwell, background_estimated=estimated,
        threshold_snr=float(null.interior_snr), threshold_counts=null.interior_threshold,
        pixel_false_alarm=alpha, false_alarms_per_map=fa, n_pixels=int(ny * nx),
    )


def _candidates(grid: _Grid, merged: list) -> list[Candidate]:
    """The merged rows as candidates, flagged near the region's edge, most significant first."""
    lo = np.array([grid.x[0], grid.y[0]]) - grid.pitch / 2.0
    hi = np.array([grid.x[-1], grid.y[-1]]) + grid.pitch / 2.0
    margin = np.maximum(grid.sigma, grid.pitch)
    cands = []
    for row, n_merged, nearest in merged:
        xf, yf, rate, z, ex, ey, j, i, origin = row
        pos = np.array([xf, yf])
        edge = bool(np.any(pos - lo < margin) or np.any(hi - pos < margin))
        cands.append(Candidate(
            x_um=float(xf), y_um=float(yf), rate_cps=float(rate), significance=float(z),
            edge=edge, close_pair=n_merged > 1, x_err_um=float(ex), y_err_um=float(ey),
            n_merged=int(n_merged), nearest_sigmas=float(nearest), pixel=(int(j), int(i)),
            origin=str(origin),
        ))
    cands.sort(key=lambda c: -c.significance)
    return cands


def _rate_map(image_cps, tile_pixels: int) -> np.ndarray:
    """The (ny, nx) rates (counts/s) as an array without copying a memory map, checked finite
    and >= 0 a band of rows of at most ``tile_pixels`` pixels at a time."""
    image = image_cps if isinstance(image_cps, np.ndarray) else np.asarray(image_cps, float)
    if image.ndim != 2:
        raise ValueError(f"image_cps must have shape NxN, got {image.shape}")
    ny, nx = image.shape
    rows = max(1, int(tile_pixels) // max(nx, 1))
    finite = non_negative = True
    for j in range(0, max(ny, 1), rows):
        band = np.asarray(image[j : j + rows], dtype=float)
        finite = finite and bool(np.all(np.isfinite(band)))
        non_negative = non_negative and not bool(np.any(band < 0))
    if not finite:
        raise ValueError("image_cps must be finite (no NaN or inf)")
    if not non_negative:
        raise ValueError("image_cps must be >= 0 (count rates)")
    return image


def _grid_axis(name: str, value, n: int) -> np.ndarray:
    arr = _validate.finite_array(name, value, (None,))
    if arr.shape[0] != n:
        raise ValueError(f"{name} must have {n} values (the image's size on that axis), "
                         f"got {arr.shape[0]}")
    if n < 2:
        raise ValueError(f"{name} must have at least 2 pixel centres, got {n}")
    step = np.diff(arr)
    if np.any(step <= 0) or np.ptp(step) > 1e-6 * step.mean():
        raise ValueError(f"{name} must be increasing and evenly spaced")
    return arr


def _merge_close(raw: list, sigma: np.ndarray, min_sep: float) -> list:
    """Greedy merge, strongest first: [(row, n_merged, nearest_sigmas)] of the kept maxima.

    Each row goes into the first kept one (in the order kept) closer than ``min_sep``
    (normalised lateral distance), else it is kept; kept rows are found by cells of side
    ``min_sep``, so the merge takes a time linear in the number of rows.
    """
    order = sorted(range(len(raw)), key=lambda k: -raw[k][3])
    pos = np.array([r[:2] for r in raw], dtype=float).reshape(-1, 2) / sigma
    kept: list[int] = []  # indices into raw, in the order kept
    n_merged: list[int] = []
    cells: dict[tuple[int, int], list[int]] = {}  # cell -> ranks in kept
    for k in order:
        rank = _first_kept_within(pos, kept, cells, k, min_sep)
        if rank is None:
            if min_sep > 0:
                cells.setdefault(_cell(pos[k], min_sep), []).append(len(kept))
            kept.append(k)
            n_merged.append(1)
        else:
            n_merged[rank] += 1
    nearest = _nearest_other(pos[kept])
    return [(raw[k], n, d) for k, n, d in zip(kept, n_merged, nearest, strict=True)]


def _cell(p: np.ndarray, side: float) -> tuple[int, int]:
    """The cell of side ``side`` holding the normalised position ``p``."""
    return int(math.floor(p[0] / side)), int(math.floor(p[1] / side))


def _first_kept_within(pos: np.ndarray, kept: list[int], cells: dict, k: int,
                       min_sep: float) -> int | None:
    """The first rank in ``kept`` whose row lies closer than ``min_sep`` to row ``k``."""
    if not min_sep > 0:
        return None
    cx, cy = _cell(pos[k], min_sep)
    near = [r for dx in (-1, 0, 1) for dy in (-1, 0, 1) for r in cells.get((cx + dx, cy + dy), ())]
    hits = [r for r in near if np.hypot(*(pos[k] - pos[kept[r]])) < min_sep]
    return min(hits) if hits else None


def _nearest_other(pos: np.ndarray) -> list[float]:
    """Normalised distance from each of ``pos`` (n, 2) to the nearest other (inf if alone)."""
    from scipy.spatial import cKDTree

    if len(pos) < 2:
        return [math.inf] * len(pos)
    tree = cKDTree(pos)
    guess, _ = tree.query(pos, k=2)
    out = []
    for a, d in enumerate(guess[:, 1]):  # the same distances as np.hypot, ties included
        others = [q for q in tree.query_ball_point(pos[a], d * (1 + 1e-9) + 1e-300) if q != a]
        out.append(float(min(np.hypot(*(pos[others] - pos[a]).T))))
    return out
