"""The simulated sample's true drift relative to the focus: a constant velocity plus a random
walk (µm, s). It is the truth the simulator moves the emitters by and the benchmarks score
against; the estimators of drift are in core (:mod:`find_plugin.core.drift_velocity` for
tracking, :mod:`find_plugin.core.survey.drift` for surveys).

The walk is generated in blocks with periodic checkpoints, so a query at any time is exact and
memory stays bounded over hours of simulated time.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np


def _vec3(value: Sequence[float] | np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers (x, y, z), got {value!r}")
    return arr


class Drift:
    """Motion of the sample relative to the focus: constant velocity plus a random walk.

    ``velocity_um_per_s`` (x, y, z) in µm/s; ``diffusion_um_per_sqrt_s`` (x, y, z): the random
    walk's standard deviation grows as ``D * sqrt(t)`` per axis. The walk is generated on a fixed
    time grid of ``step_s`` (s) and interpolated linearly, so the trajectory for a given ``seed``
    does not depend on the query times (nor on their order); offsets are zero at t = 0.

    Cost and memory: the walk is drawn in blocks of at most BLOCK_STEPS grid steps, one
    Gaussian triple per step (about 25 ns each: 0.5 s per simulated 2 h at the default 1 ms
    step; with ``step_s`` = 0.05 s the linear interpolation departs from a true Brownian path by
    about ``D * sqrt(step_s) / 2``, 0.1 nm for D = 1 nm/sqrt(s), and 2 h cost 10 ms). Only the
    latest block is kept (under 0.3 MB with its segment coefficients), plus a checkpoint (the
    walk and the random generator's state, under 1 kB) every ``checkpoint_s`` (s) of simulated
    time. A query earlier than the latest block redraws the walk from the checkpoint before it
    (at most ``checkpoint_s`` of steps; the redrawn block is cached and later past queries
    continue from it), so past queries return the same trajectory as forward ones.
    """

    #: largest number of grid steps per block
    BLOCK_STEPS = 2048
    #: queries of the latest block after which its segment coefficients are tabulated
    TABULATE_AFTER = 8

    def __init__(
        self,
        velocity_um_per_s: Sequence[float] = (0.0, 0.0, 0.0),
        diffusion_um_per_sqrt_s: Sequence[float] = (0.0, 0.0, 0.0),
        seed: int | None = 0,
        step_s: float = 1e-3,
        checkpoint_s: float = 60.0,
    ) -> None:
        self.velocity_um_per_s = _vec3(velocity_um_per_s, "velocity_um_per_s")
        diff = _vec3(diffusion_um_per_sqrt_s, "diffusion_um_per_sqrt_s")
        if np.any(diff < 0):
            raise ValueError(
                f"diffusion_um_per_sqrt_s must be >= 0, got {diffusion_um_per_sqrt_s!r}")
        self.diffusion_um_per_sqrt_s = diff
        if not step_s > 0:
            raise ValueError(f"step_s must be > 0 s, got {step_s!r}")
        self.step_s = float(step_s)
        if not checkpoint_s > 0:
            raise ValueError(f"checkpoint_s must be > 0 s, got {checkpoint_s!r}")
        self._block = max(1, min(self.BLOCK_STEPS, round(checkpoint_s / self.step_s)))
        # blocks per checkpoint
        self._every = max(1, round(checkpoint_s / (self._block * self.step_s)))
        self._scale = diff * math.sqrt(self.step_s)
        self._rng = np.random.default_rng(seed)
        self._has_walk = bool(np.any(diff > 0))
        self._has_velocity = bool(np.any(self.velocity_um_per_s != 0))
        self._zero = np.zeros(3)
        # block j covers grid points j * block .. (j + 1) * block; checkpoint c is the walk at
        # the first grid point of block c * every and the generator's state before that block
        self._checkpoints: list[tuple[np.ndarray, dict]] = []
        self._j = -1  # latest block drawn
        self._values = np.zeros((1, 3))  # walk at the grid points of block _j
        self._coef: tuple[np.ndarray, np.ndarray] | None = None  # (c0, c1) of block _j
        self._queries = 0  # offset queries of block _j so far
        # the last past block redrawn: (j, its walk, the generator positioned after it)
        self._past: tuple[int, np.ndarray, np.random.Generator] | None = None

    @property
    def is_static(self) -> bool:
        """Get whether the drift is identically zero."""
        return not (self._has_walk or self._has_velocity)

    @property
    def checkpoints(self) -> int:
        """Get the number of checkpoints kept (one per ``checkpoint_s`` of simulated time)."""
        return len(self._checkpoints)

    def _draw(self, rng: np.random.Generator, start: np.ndarray) -> np.ndarray:
        """Return the walk at the block's block + 1 grid points, from ``start``."""
        values = np.empty((self._block + 1, 3))
        values[0] = start
        np.cumsum(rng.standard_normal((self._block, 3)) * self._scale, axis=0, out=values[1:])
        values[1:] += start
        return values

    def _block_values(self, j: int) -> np.ndarray:
        """Return the walk on block ``j``'s grid points, drawing forward or redrawing."""
        if j == self._j:
            return self._values
        if j > self._j:
            while self._j < j:
                start = self._values[-1].copy()
                if (self._j + 1) % self._every == 0:
                    self._checkpoints.append((start, self._rng.bit_generator.state))
                self._values = self._draw(self._rng, start)
                self._j += 1
            self._coef = None
            self._queries = 0
            return self._values
        past = self._past
        if past is None or not past[0] <= j < past[0] - past[0] % self._every + self._every:
            c = j // self._every  # redraw from the checkpoint before block j
            start, state = self._checkpoints[c]
            rng = np.random.Generator(type(self._rng.bit_generator)())
            rng.bit_generator.state = state
            past = (c * self._every, self._draw(rng, start), rng)
        i, values, rng = past
        while i < j:  # on through the blocks between
            values = self._draw(rng, values[-1].copy())
            i += 1
        self._past = (i, values, rng)
        return values

    def _locate(self, t_s: float) -> tuple[int, int, float]:
        """Return (block j, segment a in it, fraction of the segment) for ``t_s`` > 0."""
        x = t_s / self.step_s
        k = math.ceil(x)  # the segment from grid point k - 1 to k
        j, a = divmod(k - 1, self._block)
        return j, a, x - (k - 1)

    def walk_um(self, t_s: float) -> np.ndarray:
        """Return the random-walk part of the offset (µm) at time ``t_s`` (s)."""
        if not self._has_walk or t_s <= 0:
            return self._zero.copy()
        j, a, frac = self._locate(t_s)
        values = self._block_values(j)
        return values[a] + (values[a + 1] - values[a]) * frac

    def offset_um(self, t_s: float) -> np.ndarray:
        """Return the sample displacement (x, y, z) in µm at time ``t_s`` (s)."""
        if self.is_static:
            return self._zero.copy()
        if not self._has_walk or t_s <= 0:
            return self.velocity_um_per_s * t_s
        j, a, frac = self._locate(t_s)
        if j >= self._j:  # the latest block (the common case): c0 + c1 * t
            values = self._block_values(j)
            if self._coef is None:
                self._queries += 1
                if self._queries < self.TABULATE_AFTER:  # few queries: not worth a table
                    walk = values[a] + (values[a + 1] - values[a]) * frac
                    return self.velocity_um_per_s * t_s + walk
                slope = np.diff(values, axis=0)
                first = np.arange(j * self._block, (j + 1) * self._block, dtype=float)
                self._coef = (values[:-1] - slope * first[:, None],
                              self.velocity_um_per_s + slope / self.step_s)
            c0, c1 = self._coef
            return c0[a] + c1[a] * t_s
        return self.velocity_um_per_s * t_s + self.walk_um(t_s)
