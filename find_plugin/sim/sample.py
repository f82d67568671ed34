"""The simulated sample: point-like emitters seen through a Gaussian (or a realistic) confocal PSF.

Pure numpy, no I/O. Positions are in µm, rates in counts/s (cps), times in s.

Physics model (what :meth:`Sample.detect` integrates over one dwell ``[t, t + T]``):

* Each :class:`Emitter` has a true position ``p`` (µm), a peak rate ``I_max`` (cps, the rate
  collected with the focus exactly on it) and a PSF sigma per axis (µm); the rate collected with
  the focus at ``f`` is ``I_max * exp(-sum(((f - p) / sigma)**2) / 2)``. With a PSF model
  (``Sample(psf=...)``, :mod:`find_plugin.sim.optics`) it is ``I_max * psf.weights(f - p)``
  for every emitter instead (the model's maximum, at ``p + psf.peak_offset_um``, is 1).
* Blinking is a two-state telegraph process (on -> off at ``blink_off_rate_per_s``, off -> on at
  ``blink_on_rate_per_s``); bleaching is a single exponential survival time drawn per emitter
  (rate ``bleach_rate_per_s``, independent of the illumination). The per-dwell weight of an
  emitter is the fraction of the dwell it spends on and unbleached.
* An optional per-emitter ``flicker_rel`` is a relative Gaussian fluctuation of that emitter's
  brightness per dwell (charge-state flicker, spectral wandering), used to give a field of
  emitters a spread of SNRs as in the paper.
* :class:`Drift` moves the whole sample relative to the focus: constant velocity plus a random
  walk.
* ``background_cps`` is laser-induced background (scales with the excitation), the
  :class:`Detector` adds dark counts, an optional technical (laser) noise as a relative Gaussian
  fluctuation of the excitation per dwell, and non-paralysable dead-time saturation
  ``R_measured = R / (1 + R * tau)``.
* Counts are Poisson with mean ``T * R_measured``. (A real SPAD with dead time is slightly
  sub-Poissonian; at the rates here, R * tau < 1 %, the difference is negligible.)

SNR (as in the paper, from an in-focus intensity trace): with ``N`` the emitter's counts per
dwell at focus and ``B`` the background plus dark counts per dwell, the per-dwell counts have
mean ``N + B`` and variance ``N + B`` (Poisson) plus the variance of the technical/flicker
fluctuations of the mean; we define ``SNR = N / std`` (:func:`in_focus_snr`), i.e. the peak in
units of the per-dwell noise. For pure Poisson noise and small background this is
``N / sqrt(N + B)``; when ``B << N`` it equals mean/std of the trace.

Time ordering: the random processes (blinking, drift random walk, counting) are advanced
monotonically. Each emitter's switching and bleaching times are drawn from its own random
stream, so an emitter's on/off history does not depend on when or how often it is queried.
A query at a time earlier than the latest one already served uses the current on/off state for
the part of the window that lies in the past (it does not rewind); the drift, whose walk is
checkpointed, is exact at any time.

Cost: with many emitters (:attr:`Sample.INDEX_MIN_EMITTERS`), a lateral grid index limits each
query to the emitters within reach of the focus (PSF weight >= :attr:`Sample.CUTOFF`), so a
query costs about 20 µs whatever the size of the field.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING

import numpy as np

from .drift import Drift
from .snr import background_for_snr, flicker_for_snr, in_focus_snr  # noqa: F401 - re-exported

if TYPE_CHECKING:
    from .optics import PSFModel

PAPER_SIGMA_UM: tuple[float, float, float] = (0.12, 0.10, 0.37)
"""PSF sigmas (x, y, z) in µm from the paper's Fig. 3a."""


def _vec3(value: Sequence[float] | np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite numbers (x, y, z), got {value!r}")
    return arr


def _nonneg(value: float, name: str) -> float:
    value = float(value)
    if not (value >= 0.0 and math.isfinite(value)):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return value


class EmitterState(str, Enum):
    """Photophysical state of an emitter at one instant."""

    ON = "on"
    OFF = "off"
    BLEACHED = "bleached"


@dataclass
class Emitter:
    """One point-like emitter.

    ``position_um`` (x, y, z) in µm at t = 0 (before drift); ``peak_rate_cps`` the rate collected
    with the focus on it (counts/s); ``sigma_um`` PSF sigmas per axis (µm); blinking rates in 1/s
    (``blink_off_rate_per_s`` on -> off, ``blink_on_rate_per_s`` off -> on; an on -> off rate of 0
    means the emitter never blinks, an off -> on rate of 0 means that once off it stays off);
    ``bleach_rate_per_s`` exponential bleaching rate (0: photostable); ``flicker_rel`` relative
    Gaussian brightness fluctuation per dwell (0: none).
    """

    position_um: np.ndarray
    peak_rate_cps: float
    sigma_um: tuple[float, float, float] | np.ndarray = PAPER_SIGMA_UM
    blink_off_rate_per_s: float = 0.0
    blink_on_rate_per_s: float = 0.0
    bleach_rate_per_s: float = 0.0
    flicker_rel: float = 0.0
    name: str = ""

    def __post_init__(self) -> None:
        self.position_um = _vec3(self.position_um, "position_um")
        sigma = _vec3(self.sigma_um, "sigma_um")
        if np.any(sigma <= 0):
            raise ValueError(f"sigma_um must be > 0 µm on every axis, got {self.sigma_um!r}")
        self.sigma_um = sigma
        self.peak_rate_cps = _nonneg(self.peak_rate_cps, "peak_rate_cps")
        self.blink_off_rate_per_s = _nonneg(self.blink_off_rate_per_s, "blink_off_rate_per_s")
        self.blink_on_rate_per_s = _nonneg(self.blink_on_rate_per_s, "blink_on_rate_per_s")
        self.bleach_rate_per_s = _nonneg(self.bleach_rate_per_s, "bleach_rate_per_s")
        self.flicker_rel = _nonneg(self.flicker_rel, "flicker_rel")

    @property
    def blinks(self) -> bool:
        """Get whether this emitter blinks (on -> off rate > 0)."""
        return self.blink_off_rate_per_s > 0.0

    @property
    def duty_cycle(self) -> float:
        """Get the stationary fraction of time spent on: k_on / (k_on + k_off)."""
        if not self.blinks:
            return 1.0
        k_off, k_on = self.blink_off_rate_per_s, self.blink_on_rate_per_s
        return k_on / (k_on + k_off)


@dataclass
class Detector:
    """Photon detector (SPAD) and excitation noise.

    ``dark_cps`` dark count rate (counts/s); ``dead_time_s`` non-paralysable dead time (s);
    ``technical_noise_rel`` relative Gaussian fluctuation of the excitation (laser) per dwell,
    applied to emitters and laser background alike (0: none).
    """

    dark_cps: float = 100.0
    dead_time_s: float = 22e-9
    technical_noise_rel: float = 0.0

    def __post_init__(self) -> None:
        self.dark_cps = _nonneg(self.dark_cps, "dark_cps")
        self.dead_time_s = _nonneg(self.dead_time_s, "dead_time_s")
        self.technical_noise_rel = _nonneg(self.technical_noise_rel, "technical_noise_rel")

    def saturate(self, rate_cps: float) -> float:
        """Return the measured rate (counts/s) for a true rate: R / (1 + R * dead_time)."""
        return rate_cps / (1.0 + rate_cps * self.dead_time_s)


class _Telegraph:
    """Lazily advanced on/off telegraph process of one emitter, with its own random stream."""

    __slots__ = ("k_off", "k_on", "rng", "on", "t", "next_switch")

    def __init__(self, k_off: float, k_on: float, rng: np.random.Generator) -> None:
        self.k_off = k_off
        self.k_on = k_on
        self.rng = rng
        duty = k_on / (k_on + k_off) if k_on > 0 else 1.0
        # Start from the stationary distribution (always on if it can never come back).
        self.on = bool(rng.random() < duty) if k_on > 0 else True
        self.t = 0.0
        self.next_switch = self._dwell_time()

    def _dwell_time(self) -> float:
        rate = self.k_off if self.on else self.k_on
        return self.t + (self.rng.exponential(1.0 / rate) if rate > 0 else math.inf)

    def on_time(self, a: float, b: float) -> float:
        """Return the time (s) spent on within [a, b], advancing the process to b."""
        if b <= a:
            return 0.0
        total = 0.0
        if a < self.t:  # the past: served from the current state
            past_end = min(b, self.t)
            if self.on:
                total += past_end - a
            a = past_end
        while self.next_switch <= b:
            if self.on:  # only the part of this on-period inside [a, b] counts
                total += max(0.0, self.next_switch - max(a, self.t))
            self.t = self.next_switch
            self.on = not self.on
            self.next_switch = self._dwell_time()
        if b > self.t:
            if self.on:
                total += b - max(a, self.t)
            self.t = b
        return total

    def state_at(self, t: float) -> bool:
        """Return whether on at ``t`` (advancing to ``t`` if it is in the future)."""
        if t > self.t:
            self.on_time(self.t, t)
        return self.on


class Sample:
    """Emitters plus background, detector and drift, advanced in time.

    ``emitters``: the emitters; ``background_cps``: laser background (counts/s, uniform);
    ``detector``: dark counts, dead time, technical noise; ``drift``: sample motion (None: none);
    ``seed``: seeds the counting noise and each emitter's own photophysics stream; ``psf``: a
    PSF model shared by every emitter (None: each emitter's own Gaussian of ``sigma_um``).
    """

    #: emitters whose PSF weight is below this in a dwell are skipped (their state is advanced
    #: lazily when next needed, which leaves their history unchanged)
    CUTOFF = 1e-12
    #: from this many emitters on, a lateral grid index restricts the PSF sum to the emitters
    #: within reach of the focus (weight >= CUTOFF); the others count as exactly 0
    INDEX_MIN_EMITTERS = 64

    def __init__(
        self,
        emitters: Sequence[Emitter],
        background_cps: float = 0.0,
        detector: Detector | None = None,
        drift: Drift | None = None,
        seed: int | None = 0,
        psf: PSFModel | None = None,
    ) -> None:
        self.emitters: list[Emitter] = list(emitters)
        self.psf = psf
        self.background_cps = _nonneg(background_cps, "background_cps")
        self.detector = detector if detector is not None else Detector()
        self.drift = drift if drift is not None else Drift(seed=None)
        seq = np.random.SeedSequence(seed)
        noise_seq, *emitter_seqs = seq.spawn(1 + len(self.emitters))
        self._rng = np.random.default_rng(noise_seq)
        n = len(self.emitters)
        self._pos = np.array([e.position_um for e in self.emitters], dtype=float).reshape(n, 3)
        self._inv_sigma = np.array([1.0 / e.sigma_um for e in self.emitters]).reshape(n, 3)
        self._peak = np.array([e.peak_rate_cps for e in self.emitters], dtype=float)
        self._flicker = np.array([e.flicker_rel for e in self.emitters], dtype=float)
        self._any_flicker = bool(np.any(self._flicker > 0))
        self._bleach_t = np.full(n, math.inf)
        self._blink: list[_Telegraph | None] = [None] * n
        for i, (e, s) in enumerate(zip(self.emitters, emitter_seqs, strict=True)):
            rng = np.random.default_rng(s)
            if e.bleach_rate_per_s > 0:
                self._bleach_t[i] = rng.exponential(1.0 / e.bleach_rate_per_s)
            if e.blinks:
                self._blink[i] = _Telegraph(e.blink_off_rate_per_s, e.blink_on_rate_per_s, rng)
        self._blinking = [i for i, b in enumerate(self._blink) if b is not None]
        self._any_bleach = bool(np.isfinite(self._bleach_t).any())
        self._lock = threading.RLock()  # the counter's server thread and a GUI may both ask
        self._build_index()

    # -- truth ---------------------------------------------------------------------------
    def emitter_position_um(self, i: int, t_s: float) -> np.ndarray:
        """Return emitter ``i``'s true (x, y, z) position in µm at ``t_s`` (s), drift included."""
        with self._lock:
            return self._pos[self._index(i)] + self.drift.offset_um(t_s)

    def emitter_state(self, i: int, t_s: float) -> EmitterState:
        """Return emitter ``i``'s state (on / off / bleached) at ``t_s`` (s)."""
        i = self._index(i)
        if t_s >= self._bleach_t[i]:
            return EmitterState.BLEACHED
        blink = self._blink[i]
        if blink is not None:
            with self._lock:
                if not blink.state_at(t_s):
                    return EmitterState.OFF
        return EmitterState.ON

    def peak_position_um(self, i: int, t_s: float) -> np.ndarray:
        """Return where emitter ``i``'s confocal maximum is at ``t_s`` (s), (x, y, z) µm: its
        position plus the PSF model's ``peak_offset_um`` (the focal shift; 0 for a Gaussian)."""
        shift = self.psf.peak_offset_um if self.psf is not None else 0.0
        return self.emitter_position_um(i, t_s) + shift

    def set_psf(self, psf: PSFModel | None) -> None:
        """Use ``psf`` for every emitter from now on (None: their own Gaussians); re-reads the
        emitters' ``sigma_um``."""
        with self._lock:
            self.psf = psf
            self._inv_sigma = np.array([1.0 / e.sigma_um for e in self.emitters]).reshape(-1, 3)
            self._build_index()

    def bleach_time_s(self, i: int) -> float:
        """Get the time (s) at which emitter ``i`` bleaches (inf: never)."""
        return float(self._bleach_t[self._index(i)])

    # -- faults (tests, soak runs) -----------------------------------------------------------
    def bleach(self, i: int, t_s: float) -> None:
        """Make emitter ``i`` bleach at ``t_s`` (s), irreversibly (earlier bleaching stands)."""
        with self._lock:
            k = self._index(i)
            self._bleach_t[k] = min(float(self._bleach_t[k]), float(t_s))
            self._any_bleach = True

    def displace(self, i: int, offset_um) -> None:
        """Move emitter ``i`` by ``offset_um`` (x, y, z) µm at once (a jump of the sample)."""
        offset = np.asarray(offset_um, dtype=float).reshape(3)
        with self._lock:
            self._pos[self._index(i)] += offset
            self._build_index()

    def scale_brightness(self, factor: float, i: int | None = None) -> None:
        """Multiply the peak rate of emitter ``i`` (None: every emitter) by ``factor`` >= 0."""
        if not (np.isfinite(factor) and factor >= 0):
            raise ValueError(f"factor must be a finite number >= 0, got {factor!r}")
        with self._lock:
            if i is None:
                self._peak *= float(factor)
            else:
                self._peak[self._index(i)] *= float(factor)

    def _index(self, i: int) -> int:
        n = len(self.emitters)
        if not -n <= i < n:
            raise ValueError(f"emitter index i={i!r} out of range for {n} emitters")
        return i % n

    # -- rates ---------------------------------------------------------------------------
    def _build_index(self) -> None:
        """Bin the emitters' lateral positions (at t = 0) on a grid of cells at least as wide as
        the largest lateral reach of a PSF (the distance at which its weight falls to CUTOFF),
        so that only the 3 x 3 cells around the focus can contribute."""
        self._cells: dict[tuple[int, int], np.ndarray] | None = None
        self._near_key: tuple[int, int] | None = None
        self._near_idx = np.zeros(0, dtype=np.intp)
        self._near_pos = self._near_inv_sigma = np.zeros((0, 3))
        n = len(self.emitters)
        if n < self.INDEX_MIN_EMITTERS:
            return
        k = math.sqrt(2.0 * math.log(1.0 / self.CUTOFF))
        reach = k / self._inv_sigma[:, :2]
        if self.psf is not None:  # a model's weight is 0 beyond its lateral reach
            reach = getattr(self.psf, "lateral_reach_um", None) or k * np.max(
                self.psf.fitted_sigma_um[:2])
        self._cell_um = float(np.max(reach))
        keys = np.floor(self._pos[:, :2] / self._cell_um).astype(np.int64)
        cells: dict[tuple[int, int], list[int]] = {}
        for i, (a, b) in enumerate(keys.tolist()):
            cells.setdefault((a, b), []).append(i)
        self._cells = {k: np.array(v, dtype=np.intp) for k, v in cells.items()}

    def _near(self, x_um: float, y_um: float) -> np.ndarray:
        """Return the (sorted) indices of the emitters binned within one cell of (x, y) µm
        (sample coordinates at t = 0); their positions and inverse sigmas are gathered in
        ``_near_pos`` and ``_near_inv_sigma``."""
        key = (math.floor(x_um / self._cell_um), math.floor(y_um / self._cell_um))
        if key != self._near_key:
            cells = self._cells
            assert cells is not None
            parts = [cells[c] for c in ((key[0] + a, key[1] + b) for a in (-1, 0, 1)
                                        for b in (-1, 0, 1)) if c in cells]
            idx = np.sort(np.concatenate(parts)) if parts else np.zeros(0, np.intp)
            self._near_idx, self._near_key = idx, key
            self._near_pos, self._near_inv_sigma = self._pos[idx], self._inv_sigma[idx]
        return self._near_idx

    def _psf_weights(self, focus_um: np.ndarray, t_s: float) -> np.ndarray:
        offset = None if self.drift.is_static else self.drift.offset_um(t_s)
        if self.psf is not None:
            return self._model_weights(focus_um, offset)
        if self._cells is None:
            pos = self._pos if offset is None else self._pos + offset
            u = (focus_um - pos) * self._inv_sigma
            return np.exp(-0.5 * (u * u).sum(axis=1))
        f0 = focus_um if offset is None else focus_um - offset
        idx = self._near(float(f0[0]), float(f0[1]))
        w = np.zeros(len(self._pos))
        if idx.size:
            pos = self._near_pos if offset is None else self._near_pos + offset
            u = (focus_um - pos) * self._near_inv_sigma
            w[idx] = np.exp(-0.5 * (u * u).sum(axis=1))
        return w

    def _model_weights(self, focus_um: np.ndarray, offset: np.ndarray | None) -> np.ndarray:
        """The PSF model's weights (as :meth:`_psf_weights`, the same lateral index)."""
        if self._cells is None:
            pos = self._pos if offset is None else self._pos + offset
            return self.psf.weights(focus_um - pos)
        f0 = focus_um if offset is None else focus_um - offset
        idx = self._near(float(f0[0]), float(f0[1]))
        w = np.zeros(len(self._pos))
        if idx.size:
            w[idx] = self.psf.weights(f0 - self._near_pos)
        return w

    def _on_fractions(self, w: np.ndarray, a: float, b: float) -> np.ndarray:
        """Fraction of [a, b] each emitter spends on and unbleached (for emitters with weight)."""
        dur = b - a
        if self._any_bleach:
            frac = np.clip((self._bleach_t - a) / dur, 0.0, 1.0)
        else:
            frac = np.ones_like(w)
        for i in self._blinking:
            if w[i] < self.CUTOFF or frac[i] == 0.0:
                continue
            end = min(b, self._bleach_t[i])
            frac[i] = self._blink[i].on_time(a, end) / dur
        return frac

    def expected_rate_cps(self, focus_um: Sequence[float] | np.ndarray, t_s: float) -> float:
        """Return the expected measured rate (counts/s) with the focus at ``focus_um`` (x, y, z)
        at the instant ``t_s`` (s): emitters that are on and unbleached, plus background and dark
        counts, saturated by the dead time (no technical noise)."""
        f = np.asarray(focus_um, dtype=float)
        with self._lock:
            return self._expected_rate_cps(f, t_s)

    def _expected_rate_cps(self, f: np.ndarray, t_s: float) -> float:
        w = self._psf_weights(f, t_s)
        on = (t_s < self._bleach_t).astype(float)
        for i in self._blinking:  # out-of-PSF emitters are advanced lazily, as in detect()
            if on[i] and w[i] >= self.CUTOFF and not self._blink[i].state_at(t_s):
                on[i] = 0.0
        rate = float(np.dot(self._peak * on, w)) + self.background_cps + self.detector.dark_cps
        return self.detector.saturate(rate)

    def detect(self, focus_um: Sequence[float] | np.ndarray, t_start_s: float,
               duration_s: float) -> int:
        """Return the photon counts in the window [t_start_s, t_start_s + duration_s] (s) with
        the focus held at ``focus_um`` (x, y, z, µm).

        Emitter positions are taken at the window's midpoint, on/off/bleached states are
        integrated over the window, the technical and flicker fluctuations are drawn once per
        call, and dead-time saturation is applied to the window-averaged rate (exact when no
        state changes within the window).
        """
        if not duration_s > 0:
            if duration_s == 0:
                return 0
            raise ValueError(f"duration_s must be >= 0 s, got {duration_s!r}")
        f = np.asarray(focus_um, dtype=float)
        with self._lock:
            return self._detect(f, t_start_s, duration_s)

    def _detect(self, f: np.ndarray, t_start_s: float, duration_s: float) -> int:
        t_end = t_start_s + duration_s
        w = self._psf_weights(f, t_start_s + 0.5 * duration_s)
        if self._blinking or self._any_bleach:
            w = w * self._on_fractions(w, t_start_s, t_end)
        signal = self._peak * w
        if self._any_flicker:
            signal = signal * np.maximum(
                0.0, 1.0 + self._flicker * self._rng.standard_normal(len(signal)))
        excited = float(signal.sum()) + self.background_cps
        det = self.detector
        if det.technical_noise_rel > 0:
            excited *= max(0.0, 1.0 + det.technical_noise_rel * float(self._rng.standard_normal()))
        rate = det.saturate(excited + det.dark_cps)
        return int(self._rng.poisson(rate * duration_s))

    # -- summaries -----------------------------------------------------------------------
    def in_focus_snr(self, dwell_s: float, i: int = 0) -> float:
        """Return the SNR (see :func:`in_focus_snr`) of emitter ``i`` at focus for ``dwell_s``
        (s), with measured (saturated) rates and this sample's background and detector."""
        e = self.emitters[self._index(i)]
        det = self.detector
        bg = self.background_cps
        total = det.saturate(e.peak_rate_cps + bg + det.dark_cps)
        base = det.saturate(bg + det.dark_cps)
        frac_bg = bg / (bg + det.dark_cps) if bg + det.dark_cps > 0 else 0.0
        return in_focus_snr(
            (total - base) * dwell_s, base * frac_bg * dwell_s, base * (1 - frac_bg) * dwell_s,
            det.technical_noise_rel, e.flicker_rel)
