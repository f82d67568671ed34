"""A coarse map streamed to disk: its arrays live in files, not in memory.

:class:`MapSpool` holds the (ny, nx) arrays of a scan (the rates and the times) as
``numpy`` memory maps of ``.npy`` files beside the map being made (hidden names, removed by
:meth:`MapSpool.close`). The files are allocated in full first (``posix_fallocate``), so that a
disk too small for the map is a :class:`~.checked.WriteFailed` before the scan starts, never a
bus error in the middle of it; the pixels written reach the disk as the kernel flushes them, so
the memory a scan holds stays bounded whatever the region's size.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np

from .checked import WriteFailed


class MapSpool:
    """The arrays ``names`` (float64, ``shape``, filled with NaN) of a map to be written at
    ``map_path``, on disk (see the module docstring); ``arrays[name]`` is each memory map."""

    def __init__(self, map_path: str | Path, shape: tuple[int, int],
                 names: tuple[str, ...] = ("image", "times")) -> None:
        self.map_path = Path(map_path)
        self.shape = (int(shape[0]), int(shape[1]))
        self.paths = {n: self.map_path.with_name(f".{self.map_path.name}.{n}.{os.getpid()}.npy")
                      for n in names}
        self.arrays: dict[str, np.memmap] = {}
        try:
            for name, path in self.paths.items():
                self.arrays[name] = self._allocate(path)
        except BaseException:
            self.close()
            raise

    def _allocate(self, path: Path) -> np.memmap:
        try:
            array = np.lib.format.open_memmap(path, mode="w+", dtype=np.float64,
                                              shape=self.shape)
            if hasattr(os, "posix_fallocate"):
                with open(path, "rb+") as fh:
                    os.posix_fallocate(fh.fileno(), 0, os.fstat(fh.fileno()).st_size)
        except OSError as exc:
            raise WriteFailed(self.map_path, exc) from None
        for j in range(self.shape[0]):  # row by row: no region-sized temporary
            array[j] = np.nan
        return array

    def close(self) -> None:
        """Drop the memory maps and remove their files."""
        self.arrays.clear()
        for path in self.paths.values():
            with contextlib.suppress(OSError):
                path.unlink()

    def __enter__(self) -> MapSpool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
