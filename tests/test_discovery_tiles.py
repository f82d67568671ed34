"""The candidate search in tiles: the same candidates as the whole map's, in bounded memory."""

import math
import tracemalloc

import numpy as np
import pytest
from synthetic_maps import BG, SIG, render

from find_plugin.core.survey.candidates import _merge_close, find_candidates, tile_margin_px
from find_plugin.core.survey.matched_filter import matched_kernel
from find_plugin.core.survey.scan import scan_path
from find_plugin.core.survey.tiles import plan_tiles

PIXEL = (0.3, 0.25)  # the survey's coarse pixels (µm): sigma ~0.4 pixel
DWELL = 3e-3
#: blocks of 80 x 80 pixels: with the 17-pixel margin of these pixels, cores of 46 x 46
SEAM_TILE_PIXELS = 80 * 80
#: the emitters :func:`seam_map` places on and across the seams
SEAM_EMITTERS = 13


def seam_map(seed):
    """A 92 x 92 pixel map cut into 2 x 2 tiles, with emitters on and across the seams.

    Returns (image counts/s, x µm, y µm, emitters, seam_x µm, seam_y µm).
    """
    rng = np.random.default_rng(seed)
    _, shape, x, y = scan_path(0, 0, 27.6, 23.0, PIXEL)
    assert shape == (92, 92)
    tiles = plan_tiles(shape, tile_margin_px(PIXEL, SIG), SEAM_TILE_PIXELS)
    assert len(tiles) == 4
    col, row = tiles[-1].core[1].start, tiles[-1].core[0].start
    sx, sy = (x[col - 1] + x[col]) / 2, (y[row - 1] + y[row]) / 2  # the seams (µm)
    em = [
        (sx, 5.0, 150e3),                      # on the vertical seam
        (sx + 0.1, 18.0, 60e3),                # a third of a pixel past it
        (8.0, sy, 120e3),                      # on the horizontal seam
        (20.0, sy - 0.12, 80e3),               # half a pixel before it
        (sx + 0.02, sy - 0.03, 200e3),         # where the four tiles meet
        (sx - 0.18, 8.0, 150e3), (sx + 0.18, 8.03, 100e3),  # 3 sigma across: one peak
        (4.0, sy - 0.15, 150e3), (4.02, sy + 0.15, 120e3),  # and across the other seam
        (sx - 0.3, 2.0, 200e3), (sx + 0.25, 2.02, 30e3),  # a faint neighbour on the flank
        (sx - 0.3, 14.5, 150e3), (sx + 0.3, 14.52, 110e3),  # 5 sigma across: two peaks
    ]
    while len(em) < 21:  # and others, apart from those
        ex, ey = rng.uniform(1, 26.5), rng.uniform(1, 22)
        if min(math.hypot(ex - e[0], ey - e[1]) for e in em) > 1.5:
            em.append((ex, ey, rng.uniform(30e3, 200e3)))
    img = rng.poisson(render(x, y, em) * DWELL) / DWELL
    return img, x, y, em, sx, sy


def matched(whole, tiled):
    """Pairs (whole candidate, tiled candidate) matched one to one by nearest position."""
    a, b = whole.positions_um(), tiled.positions_um()
    d = np.hypot(*(a[:, None] - b[None]).transpose(2, 0, 1))
    nearest = np.argmin(d, axis=1)
    assert len(set(nearest.tolist())) == len(a)
    return [(whole[k], tiled[int(q)]) for k, q in enumerate(nearest)]


# -- the tiles ----------------------------------------------------------------------------


@pytest.mark.parametrize("shape,margin,tile_pixels", [
    ((92, 92), (17, 17), 6400), ((300, 41), (5, 7), 2000), ((7, 1000), (3, 9), 900),
    ((250, 250), (11, 11), 62_500), ((501, 333), (17, 20), 40_000),
])
def test_tile_cores_cover_the_map_once_and_blocks_stay_within_the_tile_size(
        shape, margin, tile_pixels):
    tiles = plan_tiles(shape, margin, tile_pixels)
    cover = np.zeros(shape, dtype=int)
    for t in tiles:
        cover[t.core] += 1
        (r0, r1), (c0, c1) = ((s.start, s.stop) for s in t.block)
        assert (r1 - r0) * (c1 - c0) <= tile_pixels
        core_rows, core_cols = t.core
        # the margin on every side, except where the map ends
        assert r0 == max(0, core_rows.start - margin[0])
        assert r1 == min(shape[0], core_rows.stop + margin[0])
        assert c0 == max(0, core_cols.start - margin[1])
        assert c1 == min(shape[1], core_cols.stop + margin[1])
    assert np.all(cover == 1)
    assert (len(tiles) == 1) == (shape[0] * shape[1] <= tile_pixels)


def test_a_map_within_one_tile_is_one_tile_without_a_margin():
    (t,) = plan_tiles((120, 90), (17, 17), 120 * 90)
    assert t.core == t.block == (slice(0, 120), slice(0, 90))


def test_a_tile_too_small_for_its_margin_is_refused():
    with pytest.raises(ValueError, match="tile_pixels"):
        plan_tiles((500, 500), (40, 40), 100 * 100)


@pytest.mark.parametrize("pixel", [PIXEL, 0.05])
def test_the_margin_covers_two_neighbour_reaches_and_the_filter(pixel):
    """Two refit reaches (2 x (8 + 2 + 1) sigma) plus the matched filter's half-width."""
    rows, cols = tile_margin_px(pixel, SIG)
    pitch = np.broadcast_to(pixel, (2,))
    half_y, half_x = np.array(matched_kernel(pitch, SIG).shape) // 2
    assert rows >= 22 * SIG[1] / pitch[1] + half_y
    assert cols >= 22 * SIG[0] / pitch[0] + half_x


# -- the same candidates ------------------------------------------------------------------


@pytest.mark.parametrize("seed", [4, 5])
def test_emitters_on_the_seams_give_the_whole_maps_candidates(seed):
    img, x, y, em, sx, sy = seam_map(seed)
    whole = find_candidates(img, x, y, dwell_s=DWELL, sigma_um=SIG)
    tiled = find_candidates(img, x, y, dwell_s=DWELL, sigma_um=SIG,
                            tile_pixels=SEAM_TILE_PIXELS)
    assert len(tiled) == len(whole)
    assert abs(tiled.background_cps - whole.background_cps) <= 1e-9 * whole.background_cps
    assert (tiled.threshold_snr, tiled.threshold_counts, tiled.n_pixels) == (
        whole.threshold_snr, whole.threshold_counts, whole.n_pixels)
    for w, t in matched(whole, tiled):
        assert abs(w.x_um - t.x_um) < 0.1 * PIXEL[0] and abs(w.y_um - t.y_um) < 0.1 * PIXEL[1]
        assert (w.origin, w.close_pair, w.n_merged, w.edge) == (
            t.origin, t.close_pair, t.n_merged, t.edge)
        assert math.isclose(w.rate_cps, t.rate_cps, rel_tol=1e-3)
    # the seam emitters are there; each pair across a seam has a candidate on either side
    pos = tiled.positions_um()
    for ex, ey, _ in em[:SEAM_EMITTERS]:
        assert np.min(np.hypot(pos[:, 0] - ex, pos[:, 1] - ey)) < 0.2, (ex, ey)
    for (ax, ay, _), (bx, by, _), axis, seam in ((*em[5:7], 1, sx), (*em[7:9], 0, sy),
                                                 (*em[11:13], 1, sx)):
        pair = [c for c in tiled if math.hypot(c.x_um - (ax + bx) / 2,
                                               c.y_um - (ay + by) / 2) < 0.4]
        grid = (y, x)[axis]
        assert {bool(grid[c.pixel[axis]] > seam) for c in pair} == {False, True}


def test_a_close_pair_across_a_seam_is_merged_as_in_the_whole_map():
    img, x, y, em, sx, sy = seam_map(7)
    kw = dict(dwell_s=DWELL, sigma_um=SIG, background_cps=BG, min_separation_sigmas=6.0)
    whole = find_candidates(img, x, y, **kw)
    tiled = find_candidates(img, x, y, tile_pixels=SEAM_TILE_PIXELS, **kw)
    assert len(tiled) == len(whole)
    pairs = [(w, t) for w, t in matched(whole, tiled) if abs(w.y_um - 14.5) < 0.2
             and abs(w.x_um - sx) < 0.5]
    assert len(pairs) == 1  # the 5-sigma pair across the vertical seam: one candidate
    w, t = pairs[0]
    assert w.close_pair and t.close_pair and w.n_merged == t.n_merged == 2
    assert math.hypot(t.x_um - (sx - 0.3), t.y_um - 14.5) < 0.1  # the brighter one


def test_the_merge_keeps_the_first_kept_within_reach_and_the_nearest_distance():
    rng = np.random.default_rng(21)
    raw = [[px, py, 1.0, z, 0, 0, 0, 0, "peak"] for px, py, z in
           zip(rng.uniform(0, 4, 200), rng.uniform(0, 3, 200), rng.uniform(3, 30, 200),
               strict=True)]
    sigma = SIG
    for min_sep in (0.0, 2.0, 4.0):
        got = _merge_close(raw, sigma, min_sep)
        order = sorted(range(len(raw)), key=lambda k: -raw[k][3])
        kept = []  # the rule written out: every kept row, the first one within reach
        for k in order:
            p = np.array(raw[k][:2]) / sigma
            for entry in kept:
                if np.hypot(*(p - np.array(entry[0][:2]) / sigma)) < min_sep:
                    entry[1] += 1
                    break
            else:
                kept.append([raw[k], 1])
        assert [(row, n) for row, n, _ in got] == [(row, n) for row, n in kept]
        pos = np.array([row[:2] for row, _ in kept]) / sigma
        for a, (_, _, nearest) in enumerate(got):
            d = np.hypot(*(pos - pos[a]).T)
            d[a] = np.inf
            assert nearest == d.min()
        assert min_sep == 0.0 or len(got) < len(raw)


# -- memory -------------------------------------------------------------------------------

#: one tile's pixels in the memory tests: 300 x 300
MEMORY_TILE = 300 * 300


def peak_bytes(image, x, y, tile_pixels):
    """The peak memory (bytes) traced while searching ``image`` (already allocated), after a
    first search has imported what the search imports."""
    warm = render(x[:20], y[:20], [(x[10], y[10], 150e3)])
    find_candidates(warm, x[:20], y[:20], dwell_s=DWELL, sigma_um=SIG)
    tracemalloc.start()
    try:
        found = find_candidates(image, x, y, dwell_s=DWELL, sigma_um=SIG,
                                tile_pixels=tile_pixels)
        return tracemalloc.get_traced_memory()[1], found
    finally:
        tracemalloc.stop()


@pytest.fixture(scope="module")
def map_on_disk(tmp_path_factory):
    """A 600 x 600 pixel map (4 tiles large) on disk as a memory map, 12 emitters, and its
    pixel centres (µm)."""
    rng = np.random.default_rng(8)
    _, shape, x, y = scan_path(0, 0, 180.0, 150.0, PIXEL)
    assert shape == (600, 600) and shape[0] * shape[1] == 4 * MEMORY_TILE
    path = tmp_path_factory.mktemp("map") / "map.npy"
    big = np.lib.format.open_memmap(path, mode="w+", dtype=float, shape=shape)
    em = list(zip(rng.uniform(5, 175, 12), rng.uniform(5, 145, 12), [150e3] * 12, strict=True))
    for j in range(0, 600, 100):  # made a band at a time
        big[j : j + 100] = rng.poisson(render(x, y[j : j + 100], em) * DWELL) / DWELL
    big.flush()
    return np.load(path, mmap_mode="r"), x, y


def test_memory_of_a_map_four_tiles_large_stays_that_of_one_tile(map_on_disk):
    big, x, y = map_on_disk
    one_tile, _ = peak_bytes(np.array(big[:300, :300]), x[:300], y[:300], MEMORY_TILE)
    tiled, found = peak_bytes(big, x, y, MEMORY_TILE)
    assert len(found) == 12
    assert tiled < 2.0 * one_tile, (tiled, one_tile)
    assert one_tile > 6 * 8 * MEMORY_TILE  # the measure sees several arrays of a tile's size


def test_the_measure_sees_a_whole_map_search_grow_with_the_map(map_on_disk):
    """The control of the test above: searched whole, the same map needs over 3 tiles' worth."""
    big, x, y = map_on_disk
    one_tile, _ = peak_bytes(np.array(big[:300, :300]), x[:300], y[:300], MEMORY_TILE)
    whole, found = peak_bytes(big, x, y, 4 * MEMORY_TILE)
    assert len(found) == 12
    assert whole > 3.0 * one_tile, (whole, one_tile)
