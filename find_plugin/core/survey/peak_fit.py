"""Poisson maximum-likelihood fits of PSF peaks in a coarse map (one, two, or with their
neighbours held fixed), with Cramér-Rao errors; used by :mod:`.candidates`. Positions in µm."""

from __future__ import annotations

import math

import numpy as np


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
    _, evecs = np.linalg.eigh(cov)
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
