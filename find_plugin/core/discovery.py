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
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from scipy import ndimage, special, stats

from . import _validate

#: Lateral PSF widths (sigma_x, sigma_y) in µm measured in the paper (Fig. 3a).
DEFAULT_SIGMA_XY_UM = (0.12, 0.10)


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


# -- the matched filter and its exact null distribution --------------------------------------


def matched_kernel(pixel_um, sigma_um=DEFAULT_SIGMA_XY_UM, weight_levels: int = 8) -> np.ndarray:
    """Return the integer matched-filter kernel (rows = y, columns = x), peak ``weight_levels``.

    The kernel is the lateral PSF averaged over an emitter position uniform in one pixel cell,
    sampled at the pixel offsets and rounded to integers ``0..weight_levels``; its support ends
    where the rounded weight reaches 0 (about 2.4 sigma for 8 levels, at least the 3x3 pixels
    around the centre when the pixels are coarse).
    """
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


class _NullModel:
    """Exact background-only thresholds of the filtered map, per kernel truncation."""

    def __init__(self, kernel: np.ndarray, shape: tuple[int, int], b: float, alpha: float):
        ny, nx = shape
        ky, kx = (kernel.shape[0] // 2, kernel.shape[1] // 2)
        jj = np.arange(ny)
        ii = np.arange(nx)
        # rows/columns of the kernel cut off by the border at each pixel
        top, bottom = np.maximum(0, ky - jj), np.maximum(0, jj + ky - (ny - 1))
        left, right = np.maximum(0, kx - ii), np.maximum(0, ii + kx - (nx - 1))
        ycut = np.stack([top, bottom], axis=1)
        xcut = np.stack([left, right], axis=1)
        yconf, yinv = np.unique(ycut, axis=0, return_inverse=True)
        xconf, xinv = np.unique(xcut, axis=0, return_inverse=True)
        yinv, xinv = yinv.ravel(), xinv.ravel()
        m = int(kernel.max())
        hists = np.zeros((len(yconf), len(xconf), m))
        sum_w = np.zeros((len(yconf), len(xconf)))
        sum_w2 = np.zeros_like(sum_w)
        for a, (t, bo) in enumerate(yconf):
            for c, (le, ri) in enumerate(xconf):
                part = kernel[t : kernel.shape[0] - bo, le : kernel.shape[1] - ri]
                counts = np.bincount(part.ravel(), minlength=m + 1)[1:]
                hists[a, c] = counts
                sum_w[a, c] = part.sum()
                sum_w2[a, c] = (part.astype(float) ** 2).sum()
        flat = hists.reshape(-1, m)
        if b > 0:
            tail = compound_poisson_tail(b * flat)
            ok = tail <= alpha
            ok[:, -1] = True
            thresh = np.argmax(ok, axis=1).astype(np.int64)
        else:
            thresh = np.ones(len(flat), dtype=np.int64)  # no background: any count is a signal
        thresh = thresh.reshape(len(yconf), len(xconf))
        self.threshold = thresh[yinv[:, None], xinv[None, :]]
        self.sum_w = sum_w[yinv[:, None], xinv[None, :]]
        self.mean = b * self.sum_w
        self.sd = np.sqrt(b * sum_w2)[yinv[:, None], xinv[None, :]]
        interior = (np.flatnonzero((yconf == 0).all(axis=1)), np.flatnonzero((xconf == 0).all(1)))
        if interior[0].size and interior[1].size:
            a, c = interior[0][0], interior[1][0]
        else:  # map smaller than the kernel: report the least truncated configuration
            a, c = np.unravel_index(np.argmax(sum_w), sum_w.shape)
        self.interior_threshold = int(thresh[a, c])
        sd0 = math.sqrt(b * sum_w2[a, c])
        self.interior_snr = (
            (self.interior_threshold - b * sum_w[a, c]) / sd0 if sd0 > 0 else math.inf
        )

    def snr(self, s: np.ndarray) -> np.ndarray:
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
    """
    counts = np.asarray(counts)
    w = np.asarray(kernel, dtype=float)
    s = ndimage.correlate(counts.astype(float), w, mode="constant", cval=0.0)
    ones = ndimage.correlate(np.ones(counts.shape), w, mode="constant", cval=0.0)
    ones2 = ndimage.correlate(np.ones(counts.shape), w**2, mode="constant", cval=0.0)
    footprint = np.pad(w > 0, 1)
    footprint |= ndimage.binary_dilation(footprint)
    b = float(np.median(counts)) if np.median(counts) > 0 else float(np.mean(counts))
    for _ in range(iterations):
        z = (s - b * ones) / np.sqrt(np.maximum(b, 1e-12) * ones2)
        labels, n = ndimage.label(z > mask_snr, structure=np.ones((3, 3)))
        seeded = np.zeros(n + 1, dtype=bool)
        seeded[np.unique(labels[z > seed_snr])] = True
        seeded[0] = False
        mask = ndimage.binary_dilation(seeded[labels], structure=footprint, iterations=2)
        keep = ~mask
        if keep.sum() < 0.25 * counts.size:  # refuse to estimate from a crowded minority
            keep = ~seeded[labels]
        new = float(np.mean(counts[keep])) if keep.any() else b
        if abs(new - b) <= 1e-5 * max(b, 1e-12):
            b = new
            break
        b = new
    return b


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
) -> Discovery:
    """Find emitter candidates in a coarse confocal map (see the module docstring).

    Parameters
    ----------
    image_cps
        (ny, nx) count rates in counts/s, ``image_cps[j, i]`` at ``(x_um[i], y_um[j])``
        (:func:`image_from_scan` builds it from scan order). Rates are turned back into counts,
        ``round(rate * dwell_s)``, which is exact for a counter's rates.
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
    """
    image = _validate.finite_array("image_cps", image_cps, (None, None))
    if np.any(image < 0):
        raise ValueError("image_cps must be >= 0 (count rates)")
    ny, nx = image.shape
    x = _grid_axis("x_um", x_um, nx)
    y = _grid_axis("y_um", y_um, ny)
    dwell = float(_validate.positive("dwell_s", dwell_s))
    sigma = _sigma_pair(sigma_um)
    fa = float(_validate.positive("false_alarms_per_map", false_alarms_per_map))
    min_sep = float(_validate.non_negative("min_separation_sigmas", min_separation_sigmas))
    fit_hw = float(_validate.positive("fit_half_width_sigmas", fit_half_width_sigmas))
    if int(passes) != passes or passes < 1:
        raise ValueError(f"passes must be an integer >= 1, got {passes!r}")
    model_error = float(_validate.non_negative("model_error", model_error))
    split_min_sigmas = float(_validate.non_negative("split_min_sigmas", split_min_sigmas))
    pitch = np.array([x[1] - x[0], y[1] - y[0]])

    counts = np.rint(image * dwell).astype(np.int64)
    kernel = matched_kernel(pitch, sigma, weight_levels)
    if background_cps is None:
        b = estimate_background(counts, kernel)
        estimated = True
    else:
        b = float(_validate.non_negative("background_cps", background_cps)) * dwell
        estimated = False

    alpha = fa / counts.size
    null = _NullModel(kernel, counts.shape, b, alpha)
    s = ndimage.correlate(counts, kernel, mode="constant", cval=0)
    peaks = _local_maxima(s, s >= null.threshold, pitch, sigma)
    snr = null.snr(s)
    bmap = np.full(counts.shape, b)
    found = []  # [x, y, amp_counts, significance, err_x, err_y, j, i, origin]
    for j, i in peaks:
        xf, yf, amp, err = _fit_peak(counts, x, y, j, i, bmap, sigma, pitch, fit_hw)
        found.append([xf, yf, amp, float(snr[j, i]), err[0], err[1], j, i, "peak"])
    for _ in range(2):  # neighbours within a few sigma bias each other's fits
        found = _refit_crowded(found, counts, x, y, b, sigma, pitch, fit_hw)

    # Residual passes: maxima hidden on the flank of a brighter neighbour.
    kf = kernel.astype(float)
    for _ in range(max(0, int(passes) - 1)):
        if not found:
            break
        model = _render(found, counts.shape, x, y, sigma)
        excess = ndimage.correlate(model, kf, mode="constant", cval=0.0)
        var = (ndimage.correlate(model + b, kf**2, mode="constant", cval=0.0)
               + (model_error * excess) ** 2)
        resid = s - b * null.sum_w - excess
        z2 = resid / np.sqrt(np.maximum(var, 1e-300))
        near = excess > 0.5 * null.sd  # only where a fitted neighbour matters
        ok = near & (z2 >= null.interior_snr) & (s >= null.threshold)
        taken = {(int(f[6]), int(f[7])) for f in found}
        new = [(j, i) for j, i in _local_maxima(resid, ok, pitch, sigma) if (j, i) not in taken]
        if not new:
            break
        for j, i in new:
            xf, yf, amp, err = _fit_peak(counts, x, y, j, i, b + model, sigma, pitch, fit_hw)
            found.append([xf, yf, amp, float(z2[j, i]), err[0], err[1], j, i, "residual"])
        for _ in range(2):
            found = _refit_crowded(found, counts, x, y, b, sigma, pitch, fit_hw)

    if split and found:
        # unresolved pairs: a peak that two PSFs fit much better than one
        lr_threshold = max(float(stats.chi2.isf(min(0.5, fa / len(found)), 3)),
                           null.interior_snr**2)
        model = _render(found, counts.shape, x, y, sigma)
        out = []
        for f in found:
            own = _render([f], counts.shape, x, y, sigma)
            rows = _try_split(f, counts, x, y, b + model - own, sigma, pitch, fit_hw,
                              lr_threshold, split_min_sigmas)
            out.extend(rows if rows is not None else [f])
        found = out

    raw = [[f[0], f[1], f[2] / dwell, *f[3:]] for f in found]
    merged = _merge_close(raw, sigma, min_sep)

    lo = np.array([x[0], y[0]]) - pitch / 2.0
    hi = np.array([x[-1], y[-1]]) + pitch / 2.0
    margin = np.maximum(sigma, pitch)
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
    return Discovery(
        candidates=tuple(cands), background_cps=b / dwell, background_estimated=estimated,
        threshold_snr=float(null.interior_snr), threshold_counts=null.interior_threshold,
        pixel_false_alarm=alpha, false_alarms_per_map=fa, n_pixels=int(counts.size),
    )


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


def _local_maxima(s: np.ndarray, above: np.ndarray, pitch: np.ndarray,
                  sigma: np.ndarray) -> list[tuple[int, int]]:
    """(row, col) of local maxima of ``s`` within ~1 sigma, one per plateau, where ``above``."""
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


def _fit_k(n, xg, yg, bb, sigma, theta, lo, hi, iterations: int = 40):
    """Poisson ML fit of ``bb + sum_k A_k g(x - x_k, y - y_k)`` (fixed sigma) on pixels.

    ``theta`` (K, 3) rows (x, y, A) start the fit; ``lo``/``hi`` (K, 3) bound it. Fisher
    scoring with step halving. Returns (theta, nll, fisher) at the fit.
    """
    theta = np.array(theta, dtype=float)
    k_em = theta.shape[0]

    def parts(th):
        dx = (xg[:, None] - th[:, 0]) / sigma[0]
        dy = (yg[:, None] - th[:, 1]) / sigma[1]
        g = np.exp(-0.5 * (dx * dx + dy * dy))  # (pixels, K)
        lam = bb + g @ th[:, 2]
        jac = np.stack([th[:, 2] * g * dx / sigma[0], th[:, 2] * g * dy / sigma[1], g], axis=2)
        return lam, jac.reshape(len(n), 3 * k_em)

    def nll(lam):
        return float(np.sum(lam - n * np.log(lam)))

    lam, jac = parts(theta)
    f_old = nll(lam)
    eye = np.eye(3 * k_em)
    for _ in range(iterations):
        score = jac.T @ (n / lam - 1.0)
        fisher = (jac / lam[:, None]).T @ jac
        try:
            step = np.linalg.solve(fisher + 1e-12 * eye * np.trace(fisher), score)
        except np.linalg.LinAlgError:
            break
        step = step.reshape(k_em, 3)
        for _half in range(20):
            trial = np.clip(theta + step, lo, hi)
            trial[:, 2] = np.maximum(trial[:, 2], 1e-6)
            lam_t, jac_t = parts(trial)
            f_new = nll(lam_t)
            if f_new <= f_old + 1e-12:
                break
            step = step / 2.0
        else:
            break
        moved = np.abs(trial - theta)
        theta, lam, jac, f_old = trial, lam_t, jac_t, f_new
        if np.all(moved[:, 0] < 1e-5 * sigma[0]) and np.all(moved[:, 1] < 1e-5 * sigma[1]):
            break
    fisher = (jac / lam[:, None]).T @ jac
    return theta, f_old, fisher


def _errors(fisher: np.ndarray) -> np.ndarray:
    """(K, 3) Cramér-Rao standard errors from a Fisher matrix (nan if singular)."""
    try:
        var = np.diag(np.linalg.inv(fisher))
    except np.linalg.LinAlgError:
        var = np.full(fisher.shape[0], np.nan)
    return np.sqrt(np.maximum(var, 0.0)).reshape(-1, 3)


def _window(counts, x, y, j, i, bmap, sigma, pitch, half_width):
    ny, nx = counts.shape
    hx, hy = np.maximum(1, np.ceil(half_width * sigma / pitch)).astype(int)
    js = slice(max(0, j - hy), min(ny, j + hy + 1))
    is_ = slice(max(0, i - hx), min(nx, i + hx + 1))
    n = counts[js, is_].astype(float).ravel()
    xg, yg = (a.ravel() for a in np.meshgrid(x[is_], y[js]))
    bb = np.maximum(bmap[js, is_].ravel(), 1e-9)
    return n, xg, yg, bb


def _fit_peak(counts, x, y, j, i, bmap, sigma, pitch, half_width):
    """Poisson ML fit of bmap + A g around pixel (j, i): (x, y, A counts, (err_x, err_y)).

    ``bmap`` is the expected count map without this emitter (background, plus fitted
    neighbours). The position is kept within one pixel of the peak pixel and A >= 0; the
    errors are the Cramér-Rao bounds at the fit.
    """
    n, xg, yg, bb = _window(counts, x, y, j, i, bmap, sigma, pitch, half_width)
    # start: centroid of the excess counts in the 3x3 pixels around the peak
    near = (np.abs(xg - x[i]) <= 1.01 * pitch[0]) & (np.abs(yg - y[j]) <= 1.01 * pitch[1])
    excess = np.clip(n - bb, 0.0, None) * near
    if excess.sum() > 0:
        start = [np.sum(excess * xg) / excess.sum(), np.sum(excess * yg) / excess.sum(),
                 max(float(counts[j, i] - bmap[j, i]), 1.0)]
    else:
        start = [x[i], y[j], 1.0]
    lo = np.array([[x[i] - pitch[0], y[j] - pitch[1], 0.0]])
    hi = np.array([[x[i] + pitch[0], y[j] + pitch[1], np.inf]])
    theta, _, fisher = _fit_k(n, xg, yg, bb, sigma, [start], lo, hi)
    err = _errors(fisher)[0]
    return float(theta[0, 0]), float(theta[0, 1]), float(theta[0, 2]), err[:2]


def _try_split(f, counts, x, y, bmap, sigma, pitch, half_width, lr_threshold, min_split):
    """Test whether candidate ``f`` is two emitters; return the two rows, or None.

    Fits one and two PSFs (plus ``bmap``) in a window of ``half_width + 1`` sigma; accepts two
    when the likelihood ratio ``2 (nll_1 - nll_2)`` exceeds ``lr_threshold``, both amplitudes
    are > 3 of their errors and the components are at least ``min_split`` sigma apart (a PSF
    somewhat wider than assumed is fitted by two closer components, not split).
    """
    j, i = int(f[6]), int(f[7])
    n, xg, yg, bb = _window(counts, x, y, j, i, bmap, sigma, pitch, half_width + 1.0)
    big = np.array([[xg.min(), yg.min(), 0.0]] * 2)
    top = np.array([[xg.max(), yg.max(), np.inf]] * 2)
    one, nll1, _ = _fit_k(n, xg, yg, bb, sigma, [f[:3]], big[:1], top[:1])
    # principal axis of the excess light (normalised coordinates)
    w = np.clip(n - bb, 0.0, None)
    if w.sum() <= 0:
        return None
    u = np.column_stack([(xg - one[0, 0]) / sigma[0], (yg - one[0, 1]) / sigma[1]])
    cov = (u * w[:, None]).T @ u / w.sum()
    evals, evecs = np.linalg.eigh(cov)
    axis = evecs[:, -1] * sigma
    best = None
    for half_sep in (0.75, 1.5):
        start = [[one[0, 0] + half_sep * axis[0], one[0, 1] + half_sep * axis[1], one[0, 2] / 2],
                 [one[0, 0] - half_sep * axis[0], one[0, 1] - half_sep * axis[1], one[0, 2] / 2]]
        two, nll2, fisher = _fit_k(n, xg, yg, bb, sigma, start, big, top)
        if best is None or nll2 < best[1]:
            best = (two, nll2, fisher)
    two, nll2, fisher = best
    lr = 2.0 * (nll1 - nll2)
    err = _errors(fisher)
    sep = float(np.hypot(*((two[0, :2] - two[1, :2]) / sigma)))
    if not (lr >= lr_threshold and sep >= min_split and np.all(two[:, 2] > 3.0 * err[:, 2])):
        return None
    rows = []
    order = np.argsort(-two[:, 2])
    for rank, k in enumerate(order):
        jj = int(np.argmin(np.abs(y - two[k, 1])))
        ii = int(np.argmin(np.abs(x - two[k, 0])))
        z = f[3] if rank == 0 else math.sqrt(max(lr, 0.0))
        rows.append([two[k, 0], two[k, 1], two[k, 2], z, err[k, 0], err[k, 1], jj, ii,
                     "split"])
    return rows


def _render(found: list, shape: tuple[int, int], x: np.ndarray, y: np.ndarray,
            sigma: np.ndarray, skip: int | None = None) -> np.ndarray:
    """Expected emitter counts per pixel (no background) of the fitted candidates."""
    model = np.zeros(shape)
    for k, f in enumerate(found):
        if k == skip:
            continue
        i0, i1 = np.searchsorted(x, [f[0] - 5 * sigma[0], f[0] + 5 * sigma[0]])
        j0, j1 = np.searchsorted(y, [f[1] - 5 * sigma[1], f[1] + 5 * sigma[1]])
        gx = np.exp(-0.5 * ((x[i0:i1] - f[0]) / sigma[0]) ** 2)
        gy = np.exp(-0.5 * ((y[j0:j1] - f[1]) / sigma[1]) ** 2)
        model[j0:j1, i0:i1] += f[2] * np.outer(gy, gx)
    return model


def _refit_crowded(found, counts, x, y, b, sigma, pitch, half_width, reach: float = 6.0):
    """Refit, once, every candidate with another within ``reach`` sigma, neighbours fixed."""
    if len(found) < 2:
        return found
    pos = np.array([f[:2] for f in found]) / sigma
    out = [list(f) for f in found]
    for k, f in enumerate(found):
        d = np.hypot(*(pos - pos[k]).T)
        d[k] = np.inf
        if d.min() > reach:
            continue
        near = [out[q] for q in np.flatnonzero(d <= reach + 2.0 + half_width)]
        others = _render(near, counts.shape, x, y, sigma)
        xf, yf, amp, err = _fit_peak(counts, x, y, f[6], f[7], b + others, sigma, pitch,
                                     half_width)
        out[k][:6] = [xf, yf, amp, f[3], err[0], err[1]]
    return out


def _merge_close(raw: list, sigma: np.ndarray, min_sep: float) -> list:
    """Greedy merge, strongest first: [(row, n_merged, nearest_sigmas)] of the kept maxima."""
    order = sorted(range(len(raw)), key=lambda k: -raw[k][3])
    kept: list[list] = []  # [row, n_merged]
    for k in order:
        p = np.array(raw[k][:2]) / sigma
        for entry in kept:
            q = np.array(entry[0][:2]) / sigma
            if np.hypot(*(p - q)) < min_sep:
                entry[1] += 1
                break
        else:
            kept.append([raw[k], 1])
    pos = np.array([e[0][:2] for e in kept], dtype=float).reshape(-1, 2) / sigma
    out = []
    for a, (row, n_merged) in enumerate(kept):
        d = np.hypot(*(pos - pos[a]).T)
        d[a] = np.inf
        out.append((row, n_merged, float(d.min()) if d.size else math.inf))
    return out
