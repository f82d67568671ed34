"""Tiles of a coarse map: rectangular blocks with an overlap margin, for a bounded-memory search.

A map of (ny, nx) pixels is cut into *cores* that cover it exactly once; each core is read
together with a margin of pixels around it (its *block*, clipped to the map). Work done on a
block is kept only for what falls in its core, so that every pixel and every candidate belongs
to exactly one tile, and the margin makes the block show each core pixel the same
neighbourhood the whole map shows it. A map no larger than one block is one tile without a
margin: the whole map. Pixel indices are (row = y, column = x).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: Pixels in one block (core plus margin) by default: ~2 million, a few hundred MB of work
#: arrays for the candidate search, whatever the map's size.
DEFAULT_TILE_PIXELS = 2**21


@dataclass(frozen=True)
class Tile:
    """One tile: its ``core`` and its ``block`` (core plus margin), each (rows, columns) slices
    of the whole map; the core lies inside the block."""

    core: tuple[slice, slice]
    block: tuple[slice, slice]

    @property
    def origin(self) -> tuple[int, int]:
        """Get the (row, column) of the block's first pixel in the whole map."""
        return self.block[0].start, self.block[1].start

    @property
    def core_in_block(self) -> tuple[slice, slice]:
        """Get the core as slices of the block."""
        j0, i0 = self.origin
        rows, cols = self.core
        return slice(rows.start - j0, rows.stop - j0), slice(cols.start - i0, cols.stop - i0)

    def owns(self, j: int, i: int) -> bool:
        """Return whether whole-map pixel (j, i) is in this tile's core."""
        rows, cols = self.core
        return rows.start <= j < rows.stop and cols.start <= i < cols.stop


def plan_tiles(shape: tuple[int, int], margin_px: tuple[int, int],
               tile_pixels: int = DEFAULT_TILE_PIXELS) -> list[Tile]:
    """Return the tiles of a map of ``shape`` (ny, nx) pixels, in raster order.

    Each block (core plus ``margin_px`` = (rows, columns) on every side, clipped to the map)
    holds at most ``tile_pixels`` pixels. A map of at most ``tile_pixels`` pixels is a single
    tile, the whole map. Raises ValueError when a block of ``tile_pixels`` cannot hold a core
    as wide as its margin (the tiles would be mostly overlap).
    """
    ny, nx = int(shape[0]), int(shape[1])
    my, mx = int(margin_px[0]), int(margin_px[1])
    tile_pixels = int(tile_pixels)
    if tile_pixels < 1:
        raise ValueError(f"tile_pixels must be >= 1, got {tile_pixels!r}")
    if ny * nx <= tile_pixels:
        whole = (slice(0, ny), slice(0, nx))
        return [Tile(whole, whole)]
    ty, tx = _core_shape(ny, nx, my, mx, tile_pixels)
    tiles = []
    for j0 in range(0, ny, ty):
        for i0 in range(0, nx, tx):
            core = (slice(j0, min(ny, j0 + ty)), slice(i0, min(nx, i0 + tx)))
            block = (slice(max(0, j0 - my), min(ny, j0 + ty + my)),
                     slice(max(0, i0 - mx), min(nx, i0 + tx + mx)))
            tiles.append(Tile(core, block))
    return tiles


def _core_shape(ny: int, nx: int, my: int, mx: int, tile_pixels: int) -> tuple[int, int]:
    """(rows, columns) of a core whose block holds at most ``tile_pixels`` pixels: all the
    rows when they fit in a square block's side (no margin needed along y), else square-ish."""
    side = math.isqrt(tile_pixels)
    if ny <= side:  # one band of full height: blocks as wide as the pixels allow
        ty, by = ny, ny
    else:
        ty, by = side - 2 * my, side
    tx = min(nx, tile_pixels // by - 2 * mx)
    if ty < max(1, my) or tx < max(1, mx):
        raise ValueError(f"tile_pixels {tile_pixels} is too small for a margin of {my} x {mx} "
                         f"pixels: at least {(4 * my + 1) * (4 * mx + 1)} needed")
    return ty, tx
