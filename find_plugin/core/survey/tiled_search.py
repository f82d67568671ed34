"""The candidate search of :func:`~.candidates.find_candidates`, on one block of a map and on
the whole map tile by tile (:mod:`.tiles`), so that its memory is bounded by one block.

A block is searched as a map of its own, with the whole map's null model (its thresholds per
kernel truncation by the map's border, not the block's) and background. Each tile keeps the
rows whose peak pixel its core holds; its margin (:func:`tile_margin_px`) makes every filter,
local-maximum test, fit and refit of those rows see what it sees in the whole map. The split
test's threshold counts the whole map's candidates, so it runs in a second pass over the tiles,
each over the fitted PSFs of all the rows found in its block.

Rows are lists [x µm, y µm, amplitude counts, significance, err_x µm, err_y µm, j, i, origin].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .matched_filter import DEFAULT_SIGMA_XY_UM, _NullModel, _NullPart, _sigma_pair, matched_kernel
from .peak_fit import _fit_peak, _refit_crowded, _render, _try_split
from .scan import _pixel_pair
from .tiles import Tile

#: Normalised lateral distance (sigma) a candidate's refit reaches for its neighbours: the
#: crowding test of :func:`~.peak_fit._refit_crowded` (6) plus the 2 of its neighbour list.
_NEIGHBOUR_REACH_SIGMAS = 8.0

#: the rows' origins in the order the whole map's search makes them
_ORIGINS = ("peak", "residual", "split")


def tile_margin_px(pixel_um, sigma_um=DEFAULT_SIGMA_XY_UM, weight_levels: int = 8,
                   fit_half_width_sigmas: float = 2.0) -> tuple[int, int]:
    """Return the (rows, columns) margin in pixels of a tile of the candidate search.

    A candidate's refit uses its neighbours within ``8 + fit_half_width_sigmas`` sigma (their
    fitted PSFs), and each of them its own neighbours as far again: the margin holds both rings
    (their peaks detected and their fit windows whole, one sigma wider for the split test, as
    in the whole map), plus the filter's half-width (the filtered map is exact from there on),
    the local-maximum footprint (~1 sigma) and twice the background mask's dilation (the
    kernel's half-width plus 2 pixels). A neighbour three rings away acts on a core candidate
    only through the refits' neighbours' slight shifts. ``pixel_um`` and ``sigma_um`` are
    (x, y) or one value for both (µm).
    """
    pitch, sigma = _pixel_pair(pixel_um), _sigma_pair(sigma_um)
    kernel = matched_kernel(pitch, sigma, weight_levels)
    reach = 2.0 * (_NEIGHBOUR_REACH_SIGMAS + float(fit_half_width_sigmas) + 1.0) * sigma[::-1]
    half = np.array(kernel.shape) // 2
    footprint = np.maximum(1, np.rint(sigma[::-1] / pitch[::-1]))
    margin = np.ceil(reach / pitch[::-1]) + 3 * half + 4 + footprint
    return int(margin[0]), int(margin[1])


@dataclass(frozen=True)
class _Grid:
    """The whole map's pixel centres (µm), the PSF widths (µm) and the fit window (sigma)."""

    x: np.ndarray
    y: np.ndarray
    sigma: np.ndarray
    fit_hw: float

    @property
    def pitch(self) -> np.ndarray:
        return np.array([self.x[1] - self.x[0], self.y[1] - self.y[0]])


@dataclass(frozen=True)
class _Search:
    """What the search of every tile shares: the grid, the integer ``kernel``, the whole map's
    null model, the background ``b`` (counts per pixel) and the residual passes' settings."""

    grid: _Grid
    kernel: np.ndarray
    null: _NullModel
    b: float
    passes: int
    model_error: float


def _search_tiles(search: _Search, read, tiles: list[Tile]) -> list:
    """Every tile's candidates before the split test, in the whole map's order.

    Each block is searched as a map of its own, with the whole map's null model (thresholds
    per kernel truncation by the map's border, not the block's) and background; a row is kept
    by the tile whose core holds its peak pixel. The pixels (j, i) of the rows are the whole
    map's. Memory: one block's arrays, plus the rows.
    """
    found = []
    for tile in tiles:
        m = _Map.of_block(search.grid, read(tile.block), tile)
        j0, i0 = tile.origin
        for f in _search_block(search, m, tile):
            if tile.owns(f[6] + j0, f[7] + i0):
                found.append([*f[:6], f[6] + j0, f[7] + i0, f[8]])
    if len(tiles) > 1:  # the whole map's order: the peaks, then each pass's residuals
        found.sort(key=lambda f: (_ORIGINS.index(f[8]), f[6], f[7]))
    return found



def _search_block(search: _Search, m: _Map, tile: Tile) -> list:
    """The peak pass and the residual passes on one block (rows in the block's pixels)."""
    from scipy import ndimage

    null = search.null.part(tile.block)
    s = ndimage.correlate(m.counts, search.kernel, mode="constant", cval=0)
    found = _peak_pass(m, s, null, search.b)
    kf = search.kernel.astype(float)
    for _ in range(max(0, search.passes - 1)):
        more = _residual_pass(m, s, null, search.b, kf, found, search.model_error)
        if not more:
            break
        found = m.refit_crowded(found + more, search.b)
    return found


def _split_tiles(search: _Search, read, tiles: list[Tile], found: list, fa: float,
                 split_min_sigmas: float) -> list:
    """Unresolved pairs over the whole map: each tile tests the rows whose peak pixel its core
    holds, over the fitted PSFs of all the rows in its block; the threshold counts the
    candidates of the whole map. Rows keep the whole map's order."""
    from scipy import stats

    lr_threshold = max(float(stats.chi2.isf(min(0.5, fa / len(found)), 3)),
                       search.null.interior_snr**2)
    pixels = np.array([f[6:8] for f in found], dtype=int)
    split_of: dict[int, list] = {}
    for tile in tiles:
        (r0, r1), (c0, c1) = ((sl.start, sl.stop) for sl in tile.block)
        inside = np.flatnonzero((pixels[:, 0] >= r0) & (pixels[:, 0] < r1)
                                & (pixels[:, 1] >= c0) & (pixels[:, 1] < c1))
        own = [int(k) for k in inside if tile.owns(*pixels[k])]
        if own:
            m = _Map.of_block(search.grid, read(tile.block), tile)
            split_of.update(_split_block(m, tile, found, inside, own, search.b,
                                         lr_threshold, split_min_sigmas))
    out = []
    for k, f in enumerate(found):
        out.extend(split_of.get(k, [f]))
    return out


def _split_block(m: _Map, tile: Tile, found: list, inside: np.ndarray, own: list[int],
                 b: float, lr_threshold: float, split_min_sigmas: float) -> dict[int, list]:
    """The rows ``own`` (indices into ``found``) that split, each as its two rows (whole-map
    pixels), tested over the PSFs of the rows ``inside`` the block."""
    j0, i0 = tile.origin
    local = {int(k): [*found[k][:6], found[k][6] - j0, found[k][7] - i0, found[k][8]]
             for k in inside}
    model = m.render(list(local.values()))
    out = {}
    for k in own:
        f = local[k]
        rows = _try_split(f, m.counts, m.x, m.y, b + model - m.render([f]), m.sigma, m.pitch,
                          m.fit_hw, lr_threshold, split_min_sigmas)
        if rows is not None:
            out[k] = [[*r[:6], r[6] + j0, r[7] + i0, r[8]] for r in rows]
    return out


@dataclass(frozen=True)
class _Map:
    """The counts of a map (or of one block of it) on its pixel grid (µm), the PSF widths and
    the fit window (sigma)."""

    counts: np.ndarray
    x: np.ndarray
    y: np.ndarray
    sigma: np.ndarray
    fit_hw: float

    @classmethod
    def of_block(cls, grid: _Grid, counts: np.ndarray, tile: Tile) -> _Map:
        """Return the block of ``tile`` with its ``counts`` as a map of its own."""
        rows, cols = tile.block
        return cls(counts, grid.x[cols], grid.y[rows], grid.sigma, grid.fit_hw)

    @property
    def pitch(self) -> np.ndarray:
        return np.array([self.x[1] - self.x[0], self.y[1] - self.y[0]])

    def fit(self, j: int, i: int, bmap) -> tuple:
        """Fit one PSF at pixel (j, i) over the expected counts ``bmap`` without it."""
        return _fit_peak(self.counts, self.x, self.y, j, i, bmap, self.sigma, self.pitch,
                         self.fit_hw)

    def render(self, found: list) -> np.ndarray:
        return _render(found, self.counts.shape, self.x, self.y, self.sigma)

    def refit_crowded(self, found: list, b: float) -> list:
        """Refit, twice, the candidates with close neighbours (they bias each other's fits)."""
        for _ in range(2):
            found = _refit_crowded(found, self.counts, self.x, self.y, b, self.sigma,
                                   self.pitch, self.fit_hw)
        return found


def _peak_pass(m: _Map, s: np.ndarray, null: _NullPart, b: float) -> list:
    """Fit the local maxima of the filtered map ``s`` above the threshold: the found rows
    [x, y, amp_counts, significance, err_x, err_y, j, i, origin]."""
    snr = null.snr(s)
    bmap = np.full(m.counts.shape, b)
    found = []
    for j, i in _local_maxima(s, s >= null.threshold, m.pitch, m.sigma):
        xf, yf, amp, err = m.fit(j, i, bmap)
        found.append([xf, yf, amp, float(snr[j, i]), err[0], err[1], j, i, "peak"])
    return m.refit_crowded(found, b)


def _residual_pass(m: _Map, s: np.ndarray, null: _NullPart, b: float, kf: np.ndarray,
                   found: list, model_error: float) -> list:
    """The maxima hidden on the flank of a brighter neighbour: those of the filtered map minus
    the fitted PSFs, near them, tested against shot noise plus ``model_error`` of their light
    (new rows, fitted over the others' model)."""
    from scipy import ndimage

    if not found:
        return []
    model = m.render(found)
    excess = ndimage.correlate(model, kf, mode="constant", cval=0.0)
    var = (ndimage.correlate(model + b, kf**2, mode="constant", cval=0.0)
           + (model_error * excess) ** 2)
    resid = s - b * null.sum_w - excess
    z2 = resid / np.sqrt(np.maximum(var, 1e-300))
    near = excess > 0.5 * null.sd  # only where a fitted neighbour matters
    ok = near & (z2 >= null.interior_snr) & (s >= null.threshold)
    taken = {(int(f[6]), int(f[7])) for f in found}
    more = []
    for j, i in _local_maxima(resid, ok, m.pitch, m.sigma):
        if (j, i) not in taken:
            xf, yf, amp, err = m.fit(j, i, b + model)
            more.append([xf, yf, amp, float(z2[j, i]), err[0], err[1], j, i, "residual"])
    return more


def _local_maxima(s: np.ndarray, above: np.ndarray, pitch: np.ndarray,
                  sigma: np.ndarray) -> list[tuple[int, int]]:
    """(row, col) of local maxima of ``s`` within ~1 sigma, one per plateau, where ``above``."""
    from scipy import ndimage
    hy, hx = np.maximum(1, np.rint(sigma[::-1] / pitch[::-1])).astype(int)
    yy, xx = np.mgrid[-hy : hy + 1, -hx : hx + 1]
    footprint = (yy / hy) ** 2 + (xx / hx) ** 2 <= 1.0 + 1e-9
    footprint[hy - 1 : hy + 2, hx - 1 : hx + 2] = True  # at least the 8 neighbours
    peak = (s == ndimage.maximum_filter(s, footprint=footprint, mode="constant", cval=-1))
    peak &= above
    labels, n = ndimage.label(peak, structure=np.ones((3, 3)))
    if n == 0:
        return []
    out = []
    for sl, lab in zip(ndimage.find_objects(labels), range(1, n + 1), strict=True):
        jj, ii = np.nonzero(labels[sl] == lab)
        k = len(jj) // 2  # a plateau: its middle pixel (in raster order)
        out.append((int(jj[k] + sl[0].start), int(ii[k] + sl[1].start)))
    return out
