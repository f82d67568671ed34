"""The matched filter of a coarse map and its exact null distribution; the map's background.

The counts of a coarse map are correlated with the PSF averaged over a pixel cell, rounded to
small integer weights, so that under "background only" the filtered map is an integer sum of
independent Poisson counts whose distribution is computed exactly (compound Poisson, Panjer's
recursion). Positions in µm, rates in counts/s, times in s.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from .. import _validate
from .scan import _pixel_pair
from .tiles import Tile

#: Lateral PSF widths (sigma_x, sigma_y) in µm measured in the paper (Fig. 3a).
DEFAULT_SIGMA_XY_UM = (0.12, 0.10)


# -- the matched filter and its exact null distribution --------------------------------------


def matched_kernel(pixel_um, sigma_um=DEFAULT_SIGMA_XY_UM, weight_levels: int = 8) -> np.ndarray:
    """Return the integer matched-filter kernel (rows = y, columns = x), peak ``weight_levels``.

    The kernel is the lateral PSF averaged over an emitter position uniform in one pixel cell,
    sampled at the pixel offsets and rounded to integers ``0..weight_levels``; its support ends
    where the rounded weight reaches 0 (about 2.4 sigma for 8 levels, at least the 3x3 pixels
    around the centre when the pixels are coarse).
    """
    from scipy import special
    pitch = _pixel_pair(pixel_um)
    sigma = _sigma_pair(sigma_um)
    levels = int(weight_levels)
    if levels < 1 or levels != weight_levels:
        raise ValueError(f"weight_levels must be an integer >= 1, got {weight_levels!r}")
    half = np.ceil((4.0 * sigma + pitch) / pitch).astype(int)
    profiles = []
    for axis in (1, 0):  # y first (rows), then x (columns)
        k = np.arange(-half[axis], half[axis] + 1) * pitch[axis]
        a = (k + pitch[axis] / 2.0) / (math.sqrt(2.0) * sigma[axis])
        b = (k - pitch[axis] / 2.0) / (math.sqrt(2.0) * sigma[axis])
        profiles.append(special.erf(a) - special.erf(b))
    kern = np.outer(profiles[0], profiles[1])
    weights = np.rint(levels * kern / kern.max()).astype(np.int64)
    rows = np.flatnonzero(weights.any(axis=1))
    cols = np.flatnonzero(weights.any(axis=0))
    ry = max(int(np.max(np.abs(rows - half[1]))), 1)
    rx = max(int(np.max(np.abs(cols - half[0]))), 1)
    return weights[half[1] - ry : half[1] + ry + 1, half[0] - rx : half[0] + rx + 1]


def compound_poisson_tail(rates: np.ndarray, length: int | None = None) -> np.ndarray:
    """Return exact upper tails ``P(S >= s)`` of ``S = sum_w w N_w``, ``N_w ~ Poisson(rates[w-1])``.

    ``rates`` has shape (m,) or (C, m): the Poisson means of the counts carrying integer weight
    w = 1..m (for C independent distributions at once). The result has shape (C, length) (or
    (length,)), for s = 0..length-1; by default ``length`` reaches beyond the mean plus 40
    standard deviations. Computed by Panjer's recursion
    ``p(s) = (1/s) sum_w w rates[w-1] p(s - w)``, rescaled as it goes so that neither underflow
    of ``p(0) = exp(-sum rates)`` nor overflow can occur.
    """
    lam = np.atleast_2d(np.asarray(rates, dtype=float))
    if np.any(~np.isfinite(lam)) or np.any(lam < 0):
        raise ValueError("rates must be finite and >= 0")
    n_dist, m = lam.shape
    w = np.arange(1, m + 1, dtype=float)
    mean = lam @ w
    sd = np.sqrt(lam @ w**2)
    if length is None:
        length = int(np.ceil(np.max(mean + 40.0 * sd + 40.0 * m))) + 1
    wl = lam * w  # (C, m): w * rate_w
    p = np.zeros((n_dist, length))
    p[:, 0] = 1.0
    log_scale = np.zeros(n_dist)  # log of the factor p_true / p_stored, before normalisation
    for s in range(1, length):
        jmax = min(s, m)
        # p(s - w) for w = 1..jmax
        p[:, s] = np.einsum("cj,cj->c", wl[:, :jmax], p[:, s - 1 :: -1][:, :jmax]) / s
        big = p[:, s] > 1e250
        if np.any(big):
            p[big, : s + 1] *= 1e-250
            log_scale[big] += 250.0 * math.log(10.0)
    total = p.sum(axis=1, keepdims=True)
    tail = np.cumsum(p[:, ::-1], axis=1)[:, ::-1] / total
    return tail if np.ndim(rates) == 2 else tail[0]


def _sigma_pair(sigma_um) -> np.ndarray:
    sigma = _validate.positive("sigma_um", sigma_um)
    if sigma.ndim == 0:
        sigma = np.array([sigma, sigma])
    if sigma.shape != (2,):
        raise ValueError(f"sigma_um must be a scalar or (sigma_x, sigma_y), got {sigma_um!r}")
    return sigma.astype(float)


class _Truncation:
    """How the map's border truncates the kernel at each pixel of a (ny, nx) map.

    Pixels whose kernel loses the same rows and columns to the border share one
    *configuration*; the tables hold, per (row configuration, column configuration), the
    histogram of the kept integer weights (``hists``, weights 1..max) and their sums
    ``sum_w``, ``sum_w2`` (the filtered map of a map of ones, and of the squared kernel).
    Memory: the tables and one index per row and per column, not the map's size.
    """

    def __init__(self, kernel: np.ndarray, shape: tuple[int, int]) -> None:
        ny, nx = shape
        ky, kx = (kernel.shape[0] // 2, kernel.shape[1] // 2)
        jj = np.arange(ny)
        ii = np.arange(nx)
        # rows/columns of the kernel cut off by the border at each pixel
        top, bottom = np.maximum(0, ky - jj), np.maximum(0, jj + ky - (ny - 1))
        left, right = np.maximum(0, kx - ii), np.maximum(0, ii + kx - (nx - 1))
        self.yconf, yinv = np.unique(np.stack([top, bottom], axis=1), axis=0,
                                     return_inverse=True)
        self.xconf, xinv = np.unique(np.stack([left, right], axis=1), axis=0,
                                     return_inverse=True)
        self.yinv, self.xinv = yinv.ravel(), xinv.ravel()
        m = int(kernel.max())
        self.hists = np.zeros((len(self.yconf), len(self.xconf), m))
        self.sum_w = np.zeros((len(self.yconf), len(self.xconf)))
        self.sum_w2 = np.zeros_like(self.sum_w)
        for a, (t, bo) in enumerate(self.yconf):
            for c, (le, ri) in enumerate(self.xconf):
                part = kernel[t : kernel.shape[0] - bo, le : kernel.shape[1] - ri]
                self.hists[a, c] = np.bincount(part.ravel(), minlength=m + 1)[1:]
                self.sum_w[a, c] = part.sum()
                self.sum_w2[a, c] = (part.astype(float) ** 2).sum()

    def at(self, table: np.ndarray, block: tuple[slice, slice]) -> np.ndarray:
        """Return a per-configuration ``table`` at every pixel of ``block`` (rows, columns)."""
        return table[self.yinv[block[0]][:, None], self.xinv[block[1]][None, :]]

    def interior(self) -> tuple[int, int]:
        """Return the configuration of an untruncated kernel, or for a map smaller than the
        kernel the least truncated one."""
        rows = np.flatnonzero((self.yconf == 0).all(axis=1))
        cols = np.flatnonzero((self.xconf == 0).all(axis=1))
        if rows.size and cols.size:
            return int(rows[0]), int(cols[0])
        a, c = np.unravel_index(np.argmax(self.sum_w), self.sum_w.shape)
        return int(a), int(c)


class _NullModel:
    """Exact background-only thresholds of the filtered map, per kernel truncation.

    ``b`` is the background counts per pixel, ``alpha`` the per-pixel false-alarm probability.
    The thresholds depend only on the whole map's shape (its border), so they are computed once
    per configuration (:class:`_Truncation`) and :meth:`part` gives them on any block of it.
    """

    def __init__(self, kernel: np.ndarray, shape: tuple[int, int], b: float, alpha: float):
        self.geometry = g = _Truncation(kernel, shape)
        self.b = b
        flat = g.hists.reshape(-1, g.hists.shape[-1])
        if b > 0:
            tail = compound_poisson_tail(b * flat)
            ok = tail <= alpha
            ok[:, -1] = True
            thresh = np.argmax(ok, axis=1).astype(np.int64)
        else:
            thresh = np.ones(len(flat), dtype=np.int64)  # no background: any count is a signal
        self.thresholds = thresh.reshape(g.sum_w.shape)
        self.sds = np.sqrt(b * g.sum_w2)
        a, c = g.interior()
        self.interior_threshold = int(self.thresholds[a, c])
        sd0 = math.sqrt(b * g.sum_w2[a, c])
        self.interior_snr = (
            (self.interior_threshold - b * g.sum_w[a, c]) / sd0 if sd0 > 0 else math.inf
        )

    def part(self, block: tuple[slice, slice]) -> _NullPart:
        """Return the thresholds and the background mean and sd of ``block`` (rows, columns)."""
        g = self.geometry
        sum_w = g.at(g.sum_w, block)
        return _NullPart(g.at(self.thresholds, block), sum_w, self.b * sum_w,
                         g.at(self.sds, block), self.interior_snr)


class _NullPart:
    """The null model on one block: per pixel the ``threshold`` (counts of the filtered map),
    ``sum_w`` (the kernel weights inside the map), and the background ``mean`` and ``sd`` of
    the filtered map; ``interior_snr`` the whole map's interior threshold in sd."""

    def __init__(self, threshold: np.ndarray, sum_w: np.ndarray, mean: np.ndarray,
                 sd: np.ndarray, interior_snr: float) -> None:
        self.threshold, self.sum_w, self.mean, self.sd = threshold, sum_w, mean, sd
        self.interior_snr = interior_snr

    def snr(self, s: np.ndarray) -> np.ndarray:
        """Return the filtered map ``s`` in background sd above the background mean."""
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (s - self.mean) / self.sd
        return np.where(self.sd > 0, z, np.inf)


# -- background ------------------------------------------------------------------------------


def estimate_background(counts, kernel: np.ndarray, mask_snr: float = 3.0,
                        seed_snr: float = 6.0, iterations: int = 20) -> float:
    """Return a robust estimate of the background counts per pixel of an integer count map.

    Iterates the mean of the pixels outside an emitter mask. The mask is a hysteresis
    threshold of the filtered map ``S`` (Gaussian approximation of its background spread):
    the connected regions above ``mask_snr`` standard deviations that contain a pixel above
    ``seed_snr``, dilated twice by the kernel footprint. Emitters are masked out to where their
    light sinks into the noise, while background fluctuations (which rarely reach
    ``seed_snr``) are not, so the estimate is not biased low by masking noise.
    :func:`estimate_background_tiled` computes the same on a map read block by block.
    """
    counts = np.asarray(counts)
    whole = (slice(0, counts.shape[0]), slice(0, counts.shape[1]))
    return estimate_background_tiled(lambda block: counts[block], [Tile(whole, whole)], kernel,
                                     counts.shape, mask_snr, seed_snr, iterations)


def estimate_background_tiled(read: Callable[[tuple[slice, slice]], np.ndarray],
                              tiles: list[Tile], kernel: np.ndarray, shape: tuple[int, int],
                              mask_snr: float = 3.0, seed_snr: float = 6.0,
                              iterations: int = 20) -> float:
    """Return :func:`estimate_background` of a (ny, nx) = ``shape`` map of counts per pixel
    read one tile's block at a time (``read(block)``, :mod:`.tiles`), in streaming passes.

    The background is a statistic of the whole map: each pass sums, over the tiles' cores, the
    counts and the number of the pixels outside the mask at the current level, and the level
    is their ratio, exactly as on the whole map. The mask of a core pixel depends only on the
    pixels within the filter's half-width and twice the mask's dilation of it and on the
    connected region it belongs to, so a margin wider than those (and than an emitter's masked
    region) makes it the whole map's mask. The starting level (the median, or the mean when
    the median is 0) comes from the exact histogram of the counts. Memory: one block.
    """
    mask = _BackgroundMask(kernel, _Truncation(kernel, shape), mask_snr, seed_snr)
    cached = [mask.prepare(read(tiles[0].block))] if len(tiles) == 1 else None
    n_pixels = int(shape[0]) * int(shape[1])
    b = _starting_level(read, tiles, n_pixels)
    for _ in range(iterations):
        sums = np.zeros(4)  # counts and pixels kept, then counts and pixels not seeded
        for k, tile in enumerate(tiles):
            counts, s = cached[k] if cached else mask.prepare(read(tile.block))
            sums += mask.kept_sums(counts, s, tile, b)
        kept_sum, kept_n = sums[:2] if sums[1] >= 0.25 * n_pixels else sums[2:]
        new = float(kept_sum) / float(kept_n) if kept_n > 0 else b
        if abs(new - b) <= 1e-5 * max(b, 1e-12):
            return new
        b = new
    return b


class _BackgroundMask:
    """The emitter mask of :func:`estimate_background` on one block at a background level."""

    def __init__(self, kernel: np.ndarray, geometry: _Truncation, mask_snr: float,
                 seed_snr: float) -> None:
        from scipy import ndimage
        self.w = np.asarray(kernel, dtype=float)
        self.geometry = geometry
        self.mask_snr, self.seed_snr = mask_snr, seed_snr
        footprint = np.pad(self.w > 0, 1)
        self.footprint = footprint | ndimage.binary_dilation(footprint)

    def prepare(self, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return a block's counts and its filtered map (zero outside the block)."""
        from scipy import ndimage
        counts = np.asarray(counts)
        return counts, ndimage.correlate(counts.astype(float), self.w, mode="constant",
                                         cval=0.0)

    def kept_sums(self, counts: np.ndarray, s: np.ndarray, tile: Tile, b: float) -> np.ndarray:
        """Return, over the tile's core, the sum and the number of the counts outside the mask
        at level ``b`` (counts per pixel), then those outside the seeded regions alone."""
        from scipy import ndimage
        g = self.geometry
        ones, ones2 = g.at(g.sum_w, tile.block), g.at(g.sum_w2, tile.block)
        z = (s - b * ones) / np.sqrt(np.maximum(b, 1e-12) * ones2)
        labels, n = ndimage.label(z > self.mask_snr, structure=np.ones((3, 3)))
        seeded = np.zeros(n + 1, dtype=bool)
        seeded[np.unique(labels[z > self.seed_snr])] = True
        seeded[0] = False
        in_seeded = seeded[labels]
        mask = ndimage.binary_dilation(in_seeded, structure=self.footprint, iterations=2)
        core = tile.core_in_block
        c = counts[core]
        keep, unseeded = ~mask[core], ~in_seeded[core]
        return np.array([np.sum(c[keep], dtype=np.float64), np.count_nonzero(keep),
                         np.sum(c[unseeded], dtype=np.float64), np.count_nonzero(unseeded)])


def _starting_level(read: Callable[[tuple[slice, slice]], np.ndarray], tiles: list[Tile],
                    n_pixels: int) -> float:
    """The median of the cores' counts (their exact histogram), or their mean if it is 0."""
    values = np.zeros(0)
    number = np.zeros(0, dtype=np.int64)
    total = 0.0
    for tile in tiles:
        core = np.asarray(read(tile.block))[tile.core_in_block]
        v, c = np.unique(core, return_counts=True)
        values, inverse = np.unique(np.concatenate([values, v]), return_inverse=True)
        merged = np.zeros(values.size, dtype=np.int64)
        np.add.at(merged, inverse.ravel(), np.concatenate([number, c]))
        number = merged
        total += float(np.sum(core, dtype=np.float64))
    rank = np.cumsum(number)
    half = n_pixels // 2
    upper = float(values[np.searchsorted(rank, half, side="right")])
    median = upper if n_pixels % 2 else (
        float(values[np.searchsorted(rank, half - 1, side="right")]) + upper) / 2.0
    return median if median > 0 else total / n_pixels
