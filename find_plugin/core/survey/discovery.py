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

from .. import _validate
from .matched_filter import (
    DEFAULT_SIGMA_XY_UM,
    _NullModel,
    _sigma_pair,
    estimate_background,
    matched_kernel,
)
from .peak_fit import _fit_peak, _refit_crowded, _render, _try_split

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
    from scipy import ndimage

    image = _validate.finite_array("image_cps", image_cps, (None, None))
    if np.any(image < 0):
        raise ValueError("image_cps must be >= 0 (count rates)")
    ny, nx = image.shape
    dwell = float(_validate.positive("dwell_s", dwell_s))
    fa = float(_validate.positive("false_alarms_per_map", false_alarms_per_map))
    min_sep = float(_validate.non_negative("min_separation_sigmas", min_separation_sigmas))
    if int(passes) != passes or passes < 1:
        raise ValueError(f"passes must be an integer >= 1, got {passes!r}")
    model_error = float(_validate.non_negative("model_error", model_error))
    split_min_sigmas = float(_validate.non_negative("split_min_sigmas", split_min_sigmas))
    m = _Map(np.rint(image * dwell).astype(np.int64), _grid_axis("x_um", x_um, nx),
             _grid_axis("y_um", y_um, ny), _sigma_pair(sigma_um),
             float(_validate.positive("fit_half_width_sigmas", fit_half_width_sigmas)))
    kernel = matched_kernel(m.pitch, m.sigma, weight_levels)
    estimated = background_cps is None
    b = (estimate_background(m.counts, kernel) if estimated
         else float(_validate.non_negative("background_cps", background_cps)) * dwell)

    alpha = fa / m.counts.size
    null = _NullModel(kernel, m.counts.shape, b, alpha)
    s = ndimage.correlate(m.counts, kernel, mode="constant", cval=0)
    found = _peak_pass(m, s, null, b)
    for _ in range(max(0, int(passes) - 1)):
        more = _residual_pass(m, s, null, b, kernel.astype(float), found, model_error)
        if not more:
            break
        found = m.refit_crowded(found + more, b)
    if split and found:
        found = _split_pairs(m, found, b, null, fa, split_min_sigmas)

    raw = [[f[0], f[1], f[2] / dwell, *f[3:]] for f in found]
    cands = _candidates(m, _merge_close(raw, m.sigma, min_sep))
    return Discovery(
        candidates=tuple(cands), background_cps=b / dwell, background_estimated=estimated,
        threshold_snr=float(null.interior_snr), threshold_counts=null.interior_threshold,
        pixel_false_alarm=alpha, false_alarms_per_map=fa, n_pixels=int(m.counts.size),
    )


@dataclass(frozen=True)
class _Map:
    """The counts of a map on its pixel grid (µm), the PSF widths and the fit window (sigma)."""

    counts: np.ndarray
    x: np.ndarray
    y: np.ndarray
    sigma: np.ndarray
    fit_hw: float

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


def _peak_pass(m: _Map, s: np.ndarray, null: _NullModel, b: float) -> list:
    """Fit the local maxima of the filtered map ``s`` above the threshold: the found rows
    [x, y, amp_counts, significance, err_x, err_y, j, i, origin]."""
    snr = null.snr(s)
    bmap = np.full(m.counts.shape, b)
    found = []
    for j, i in _local_maxima(s, s >= null.threshold, m.pitch, m.sigma):
        xf, yf, amp, err = m.fit(j, i, bmap)
        found.append([xf, yf, amp, float(snr[j, i]), err[0], err[1], j, i, "peak"])
    return m.refit_crowded(found, b)


def _residual_pass(m: _Map, s: np.ndarray, null: _NullModel, b: float, kf: np.ndarray,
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


def _split_pairs(m: _Map, found: list, b: float, null: _NullModel, fa: float,
                 split_min_sigmas: float) -> list:
    """Unresolved pairs: each peak that two PSFs fit much better than one becomes two rows."""
    from scipy import stats

    lr_threshold = max(float(stats.chi2.isf(min(0.5, fa / len(found)), 3)),
                       null.interior_snr**2)
    model = m.render(found)
    out = []
    for f in found:
        rows = _try_split(f, m.counts, m.x, m.y, b + model - m.render([f]), m.sigma, m.pitch,
                          m.fit_hw, lr_threshold, split_min_sigmas)
        out.extend(rows if rows is not None else [f])
    return out


def _candidates(m: _Map, merged: list) -> list[Candidate]:
    """The merged rows as candidates, flagged near the region's edge, most significant first."""
    lo = np.array([m.x[0], m.y[0]]) - m.pitch / 2.0
    hi = np.array([m.x[-1], m.y[-1]]) + m.pitch / 2.0
    margin = np.maximum(m.sigma, m.pitch)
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
