"""The matched filter of a coarse map and its exact null distribution; the map's background.

The counts of a coarse map are correlated with the PSF averaged over a pixel cell, rounded to
small integer weights, so that under "background only" the filtered map is an integer sum of
independent Poisson counts whose distribution is computed exactly (compound Poisson, Panjer's
recursion). Positions in µm, rates in counts/s, times in s.
"""

from __future__ import annotations

import math

import numpy as np

from .. import _validate
from .scan import _pixel_pair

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
    from scipy import ndimage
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
