"""Candidate discovery in coarse 2D maps: scan order, exact null, detection, flags, errors."""

import math

import numpy as np
import pytest
from scipy import ndimage, stats
from synthetic_maps import BG, SIG, render

from find_plugin.core.survey.candidates import find_candidates
from find_plugin.core.survey.matched_filter import compound_poisson_tail, matched_kernel
from find_plugin.core.survey.scan import image_from_scan, scan_path

#: For tests that count candidates exactly: a noise detection anywhere is then a 1e-4 event.
TIGHT = 1e-4


def find_tight(img, x, y, dwell, **kwargs):
    """find_candidates with the true background and TIGHT false alarms."""
    return find_candidates(img, x, y, dwell_s=dwell, background_cps=BG,
                           false_alarms_per_map=TIGHT, **kwargs)


def poisson_map(rng, rate, dwell):
    return rng.poisson(rate * dwell) / dwell


# -- scan path -------------------------------------------------------------------------------


def test_scan_path_is_boustrophedon_and_covers_the_region():
    pts, shape, x, y = scan_path(1.0, 2.0, 3.05, 3.0, 0.25)
    ny, nx = shape
    assert (ny, nx) == (4, 9) and pts.shape == (ny * nx, 2)
    # cells of one pitch around the centres cover the region, overhanging by < 1 pixel
    assert x[0] - 0.125 <= 1.0 and x[-1] + 0.125 >= 3.05 and (x[-1] - x[0]) < 3.05 - 1.0
    assert y[0] - 0.125 <= 2.0 and y[-1] + 0.125 >= 3.0
    assert np.allclose(np.diff(x), 0.25) and np.allclose(np.diff(y), 0.25)
    rows = pts.reshape(ny, nx, 2)
    assert np.allclose(rows[0, :, 0], x) and np.allclose(rows[1, :, 0], x[::-1])
    assert np.allclose(rows[2, :, 0], x) and np.allclose(rows[:, 0, 1], y)
    # successive points are one pitch apart: no fly-back across the region
    steps = np.hypot(*np.diff(pts, axis=0).T)
    assert np.allclose(steps, 0.25)


def test_scan_path_rectangular_pixels_and_image_round_trip():
    pts, shape, x, y = scan_path(0, 0, 1.2, 1.0, (0.3, 0.25))
    assert shape == (4, 4)
    assert np.allclose(np.diff(x), 0.3) and np.allclose(np.diff(y), 0.25)
    image = image_from_scan(np.arange(pts.shape[0]), shape)
    xx, yy = np.meshgrid(x, y)
    # the value recorded at point k lands at that point's pixel
    for k, (px, py) in enumerate(pts):
        j, i = np.argmin(np.abs(y - py)), np.argmin(np.abs(x - px))
        assert image[j, i] == k and xx[j, i] == px and yy[j, i] == py


@pytest.mark.parametrize("args,name", [
    ((0, 0, 0, 1, 0.1), "x1"), ((0, 1, 1, 1, 0.1), "y1"), ((0, 0, 1, 1, 0.0), "pixel_um"),
    ((0, 0, 1, 1, -0.1), "pixel_um"), ((math.nan, 0, 1, 1, 0.1), "x0"),
    ((0, 0, 1, 1, (0.1, 0.1, 0.1)), "pixel_um"),
])
def test_scan_path_rejects_bad_input(args, name):
    with pytest.raises(ValueError, match=name):
        scan_path(*args)


def test_image_from_scan_rejects_wrong_length():
    with pytest.raises(ValueError, match="values"):
        image_from_scan(np.arange(5), (2, 3))


# -- the exact background distribution -------------------------------------------------------


@pytest.mark.parametrize("lam", [0.3, 7.0, 2500.0])
def test_compound_poisson_tail_with_unit_weights_is_the_poisson_tail(lam):
    tail = compound_poisson_tail(np.array([lam]))
    s = np.arange(len(tail))
    want = stats.poisson.sf(s - 1, lam)
    big = want > 1e-30  # far above the truncation of the computed range
    assert np.allclose(tail[big], want[big], rtol=1e-8, atol=1e-300)


def test_compound_poisson_tail_matches_direct_convolution():
    rates = np.array([0.7, 0.0, 0.4, 1.1])  # weights 1, 2, 3, 4
    length = 80
    pmf = np.zeros(length)
    pmf[0] = 1.0
    for w, lam in enumerate(rates, start=1):
        part = np.zeros(length)
        part[::w] = stats.poisson.pmf(np.arange(len(part[::w])), lam)
        pmf = np.convolve(pmf, part)[:length]
    want = 1.0 - np.r_[0.0, np.cumsum(pmf)[:-1]]
    got = compound_poisson_tail(rates, length)
    keep = want > 1e-12
    assert np.allclose(got[keep], want[keep], rtol=1e-7)


def test_filtered_background_exceeds_a_level_as_often_as_the_exact_tail_says():
    rng = np.random.default_rng(11)
    pitch, b = 0.1, 1.3
    kern = matched_kernel(pitch, SIG)
    m = int(kern.max())
    hist = np.bincount(kern.ravel(), minlength=m + 1)[1:]
    tail = compound_poisson_tail(b * hist)
    level = int(np.argmax(tail <= 2e-3))  # a level with a few hundred expected exceedances
    p = tail[level]
    counts = rng.poisson(b, (5, 220, 220))
    s = np.stack([ndimage.correlate(c, kern, mode="constant") for c in counts])
    ky, kx = kern.shape[0] // 2, kern.shape[1] // 2
    interior = s[:, ky:-ky, kx:-kx]
    n = interior.size
    hits = int(np.sum(interior >= level))
    # exceedances cluster over at most one kernel footprint: variance <= n p (kernel pixels)
    tol = 4.0 * math.sqrt(n * p * np.count_nonzero(kern))
    assert abs(hits - n * p) <= tol


# -- detection -------------------------------------------------------------------------------


def test_false_detections_on_background_stay_within_the_stated_bound():
    rng = np.random.default_rng(5)
    pts, shape, x, y = scan_path(0, 0, 20, 20, 0.2)
    dwell, fa, maps = 1e-3, 1.0, 20
    total = 0
    for _ in range(maps):
        img = poisson_map(rng, np.full(shape, BG), dwell)
        total += len(find_candidates(img, x, y, dwell_s=dwell, background_cps=BG,
                                     false_alarms_per_map=fa))
    # the count is a sum over maps of at most fa expected each: Poisson-like tail bound
    bound = maps * fa
    assert total <= bound + 4.0 * math.sqrt(bound)


def test_background_is_estimated_within_its_standard_error_despite_emitters():
    rng = np.random.default_rng(6)
    pts, shape, x, y = scan_path(0, 0, 20, 20, 0.2)
    dwell = 2e-3
    em = [(ex, ey, a) for ex, ey, a in zip(rng.uniform(0, 20, 40), rng.uniform(0, 20, 40),
                                           rng.uniform(25e3, 250e3, 40), strict=True)]
    img = poisson_map(rng, render(x, y, em), dwell)
    res = find_candidates(img, x, y, dwell_s=dwell)
    assert res.background_estimated
    se = math.sqrt(BG * dwell / img.size) / dwell  # standard error of a mean of all pixels
    assert abs(res.background_cps - BG) <= 5.0 * se


def test_isolated_emitters_are_found_with_positions_consistent_with_their_errors():
    rng = np.random.default_rng(7)
    pts, shape, x, y = scan_path(0, 0, 24, 24, 0.2)
    dwell = 2e-3
    cx, cy = np.meshgrid(np.arange(2, 23, 3.0), np.arange(2, 23, 3.0))
    truth = np.column_stack([cx.ravel(), cy.ravel()]) + rng.uniform(-0.1, 0.1, (cx.size, 2))
    amp = rng.uniform(60e3, 200e3, len(truth))
    img = poisson_map(rng, render(x, y, [(*p, a) for p, a in zip(truth, amp, strict=True)]),
                      dwell)
    res = find_tight(img, x, y, dwell)
    assert len(res) == len(truth)
    pos = res.positions_um()
    match = np.argmin(np.hypot(*(truth[:, None] - pos[None]).transpose(2, 0, 1)), axis=1)
    assert len(set(match)) == len(truth)
    cands = [res[k] for k in match]
    z = np.array([[(c.x_um - t[0]) / c.x_err_um, (c.y_um - t[1]) / c.y_err_um]
                  for c, t in zip(cands, truth, strict=True)])
    dof = z.size  # Cramér-Rao errors of an efficient fit: sum of z^2 ~ chi2(dof)
    assert stats.chi2.ppf(1e-4, dof) <= np.sum(z**2) <= stats.chi2.ppf(1 - 1e-4, dof)
    ratio = np.array([c.rate_cps for c in cands]) / amp
    assert abs(ratio.mean() - 1.0) <= 4.0 * ratio.std(ddof=1) / math.sqrt(len(ratio))
    assert all(c.significance >= res.threshold_snr for c in res)
    assert not any(c.edge or c.close_pair for c in res)


def test_faint_neighbour_on_a_bright_flank_is_found_by_the_residual_pass():
    rng = np.random.default_rng(8)
    pts, shape, x, y = scan_path(0, 0, 6, 6, 0.2)
    dwell = 5e-3
    em = [(3.0, 3.0, 200e3), (3.55, 3.02, 30e3)]  # 4.6 sigma_x apart, 1/7 as bright
    img = poisson_map(rng, render(x, y, em), dwell)
    one = find_tight(img, x, y, dwell, passes=1, split=False)
    two = find_tight(img, x, y, dwell)
    assert len(one) == 1
    assert len(two) == 2 and sum(c.origin == "residual" for c in two) == 1
    faint = next(c for c in two if c.origin == "residual")
    assert math.hypot(faint.x_um - 3.55, faint.y_um - 3.02) < 0.1


def test_an_unresolved_pair_in_one_peak_is_split_into_two():
    rng = np.random.default_rng(12)
    pts, shape, x, y = scan_path(0, 0, 6, 6, 0.25)
    dwell = 2e-3
    em = [(3.0, 3.0, 120e3), (3.36, 3.05, 90e3)]  # 3 sigma_x apart: one peak at 0.25 µm pixels
    img = poisson_map(rng, render(x, y, em), dwell)
    whole = find_tight(img, x, y, dwell, split=False, passes=1)
    assert len(whole) == 1
    res = find_tight(img, x, y, dwell, passes=1)
    assert len(res) == 2 and {c.origin for c in res} == {"split"}
    for ex, ey, _ in em:
        assert min(math.hypot(c.x_um - ex, c.y_um - ey) for c in res) < 0.1
    assert len(find_tight(img, x, y, dwell)) == 2


def wide_psf_maps(rng, widen, maps=3):
    """Maps of 16 bright emitters whose PSF is ``widen`` times wider than assumed."""
    pts, shape, x, y = scan_path(0, 0, 12, 12, 0.2)
    dwell = 2e-3
    cx, cy = np.meshgrid(np.arange(1.5, 11, 3.0), np.arange(1.5, 11, 3.0))
    xx, yy = np.meshgrid(x, y)
    out = []
    for _ in range(maps):
        img = np.full(xx.shape, BG)
        for ex, ey in zip(cx.ravel(), cy.ravel(), strict=True):
            img += 200e3 * np.exp(-0.5 * (((xx - ex) / (widen * SIG[0])) ** 2
                                          + ((yy - ey) / (widen * SIG[1])) ** 2))
        out.append(poisson_map(rng, img, dwell))
    return out, x, y, dwell, cx.size


def test_single_emitters_are_not_split():
    rng = np.random.default_rng(13)
    maps, x, y, dwell, n = wide_psf_maps(rng, 1.0)
    for img in maps:  # the right PSF: a false split is a < 0.01-per-map event
        res = find_tight(img, x, y, dwell)
        assert len(res) == n and all(c.origin == "peak" and not c.close_pair for c in res)


def test_a_20_percent_wider_psf_is_not_flagged_thanks_to_the_split_separation_guard():
    rng = np.random.default_rng(14)
    maps, x, y, dwell, n = wide_psf_maps(rng, 1.2)
    flags = [sum(c.close_pair for c in find_tight(img, x, y, dwell))
             for img in maps]
    loose = [sum(c.close_pair for c in find_tight(img, x, y, dwell, split_min_sigmas=1.0))
             for img in maps]
    assert sum(flags) == 0
    assert sum(loose) > 0  # without the guard the mismatch is split into false close pairs


def test_close_maxima_are_merged_into_the_brighter_and_flagged():
    rng = np.random.default_rng(9)
    pts, shape, x, y = scan_path(0, 0, 4, 4, 0.05)
    dwell = 2e-3
    em = [(2.0, 2.0, 150e3), (2.42, 2.0, 100e3)]  # 3.5 sigma_x apart: two maxima
    img = poisson_map(rng, render(x, y, em), dwell)
    apart = find_tight(img, x, y, dwell)
    assert len(apart) == 2 and not any(c.close_pair for c in apart)
    assert all(abs(c.nearest_sigmas - 3.5) < 0.5 for c in apart)
    merged = find_tight(img, x, y, dwell, min_separation_sigmas=4.0)
    assert len(merged) == 1
    c = merged[0]
    assert c.close_pair and c.n_merged == 2
    assert math.hypot(c.x_um - 2.0, c.y_um - 2.0) < 0.05  # kept at the brighter emitter


def test_candidates_at_the_border_are_kept_and_flagged():
    rng = np.random.default_rng(10)
    pts, shape, x, y = scan_path(0, 0, 5, 5, 0.1)
    dwell = 2e-3
    em = [(0.06, 2.5, 150e3), (2.5, 4.95, 150e3), (2.5, 2.5, 150e3)]
    img = poisson_map(rng, render(x, y, em), dwell)
    res = find_tight(img, x, y, dwell)
    assert len(res) == 3
    by_pos = sorted(res, key=lambda c: (round(c.x_um), round(c.y_um)))
    assert by_pos[0].edge and by_pos[2].edge and not by_pos[1].edge


@pytest.mark.parametrize("kwargs,name", [
    (dict(image_cps=-np.ones((5, 5))), "image_cps"),
    (dict(x_um=np.arange(4.0)), "x_um"),
    (dict(y_um=np.array([0, 1, 3, 4, 5.0])), "y_um"),
    (dict(dwell_s=0.0), "dwell_s"),
    (dict(false_alarms_per_map=0.0), "false_alarms_per_map"),
    (dict(background_cps=-1.0), "background_cps"),
    (dict(sigma_um=(0.1, 0.1, 0.3)), "sigma_um"),
    (dict(passes=0), "passes"),
])
def test_find_candidates_rejects_bad_input(kwargs, name):
    args = dict(image_cps=np.full((5, 5), BG), x_um=np.arange(5.0), y_um=np.arange(5.0),
                dwell_s=1e-3)
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        find_candidates(args.pop("image_cps"), args.pop("x_um"), args.pop("y_um"), **args)
