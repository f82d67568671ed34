"""Is a focused peak one emitter along z, or two at different depths (an *axial blend*)?

Two emitters laterally within a sigma of each other but 1.5-2.5 axial sigmas apart make one
peak between them in z. The lateral ring of :mod:`.pair_fit` sees one round emitter there, and
the focus ends where neither emitter's target zone is. Along z such a peak is flatter than one
emitter's: the *axial height* h = 1 - (s+ + s-) / (2 c), with c the rate above background at
the focus and s+- those one calibrated axial sigma above and below it, is 1 - exp(-1/2) = 0.39
for a Gaussian at its calibrated sigma (0.34-0.46 for an axial sigma calibrated within +-10 %
and under the simulator's realistic PSFs, which are sharper along z than their fitted
Gaussian), but 0.03-0.24 at a blend whose maximum lies outside the brighter member's zone (two
emitters 1.5-2.1 axial sigmas apart, the dimmer at least 3/4 as bright).

:func:`axial_profile` judges rounds of the two probes' counts against the centre's, which
the survey's intensity trace at the focus measures (a hundred dwells: its mean, and the
emitter's brightness flicker beyond Poisson from its scatter, taken at its one-sigma upper
bound for the samples it rests on, as the final check does). The height's noise is the
probes' counting statistics and that flicker, and the centre's. The peak is a blend when the
height is below :data:`HEIGHT_FLOOR` by more than :data:`BLEND_Z` of its standard deviations;
it is decided one emitter when it is above the floor by :data:`SINGLE_Z` of them.

:func:`axial_offset` uses the same two probes to say where the peak lies along z: the depth of
a "beside" verdict's emitter, which the ring's two-emitter fit sets from a Gaussian axial
model that an aberrated PSF breaks, is centred with it before the trace is recorded.

Normalised units: probe offsets in calibrated axial sigmas; counts per dwell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._special import variance_upper_factor

#: The probes' distance above and below the focus (calibrated axial sigmas).
PROBE_Z = 1.0
#: A single emitter's axial height is above this (0.34 at an axial sigma calibrated 10 % too
#: small, the least a user's calibration gives; 0.39 at the calibrated sigma).
HEIGHT_FLOOR = 0.28
#: Standard deviations below the floor that make a peak a blend (a single emitter 2.5 sd below
#: its least height is flagged with P < 0.6 %, and one at the calibrated sigma far less) ...
BLEND_Z = 2.5
#: ... and above it that decide it is one emitter (no more rounds).
SINGLE_Z = 1.0
#: Rounds (of the two probes) measured at least and at most.
MIN_ROUNDS, MAX_ROUNDS = 2, 12


@dataclass(frozen=True)
class Centre:
    """The rate at the focus as the trace measured it: ``counts`` the mean counts per probe
    dwell, ``counts_var`` the variance of that mean, ``flicker_sq`` the emitter's relative
    brightness variance per dwell beyond Poisson (at its upper bound)."""

    counts: float
    counts_var: float
    flicker_sq: float


def centre_from_trace(trace_counts, dwell_ratio: float, background: float) -> Centre:
    """The :class:`Centre` a trace of counts per trace dwell gives, ``dwell_ratio`` the probe
    dwell over the trace's, ``background`` the background's counts per probe dwell."""
    n = np.asarray(trace_counts, dtype=float)
    n = n[np.isfinite(n)]
    if n.size < 2:
        return Centre(math.nan, math.inf, 0.0)
    mean, var = float(n.mean()), float(n.var(ddof=1))
    signal = mean - background / dwell_ratio
    f2 = 0.0
    if signal > 0:
        f2 = max(var - max(mean, 0.0), 0.0) / signal**2 * float(
            variance_upper_factor(n.size - 1))
    ratio = float(dwell_ratio)
    return Centre(mean * ratio, var * ratio**2 / n.size, f2)


@dataclass(frozen=True)
class AxialProfile:
    """The axial height of a focused peak: ``height`` and its standard deviation ``height_sd``
    from ``rounds`` rounds used (of ``measured``), and the verdict."""

    height: float
    height_sd: float
    rounds: int
    measured: int

    @property
    def blend(self) -> bool:
        """Whether the peak is significantly flatter along z than one emitter's."""
        return bool(self.height + BLEND_Z * self.height_sd < HEIGHT_FLOOR)

    @property
    def single(self) -> bool:
        """Whether the peak is decided to be one emitter's along z."""
        return bool(self.height - SINGLE_Z * self.height_sd > HEIGHT_FLOOR)

    @property
    def decided(self) -> bool:
        """Whether more rounds are not needed (decided, or the rounds are spent)."""
        if self.measured >= MAX_ROUNDS or not math.isfinite(self.height):
            return True  # (no height: no signal at the centre, nothing to judge)
        return self.measured >= MIN_ROUNDS and (self.blend or self.single)

    def describe(self) -> str:
        """Return the blend's verdict for people (one line, no commas)."""
        return (f"the peak is flatter along z than one emitter's (axial height "
                f"{self.height:.2f} +- {self.height_sd:.2f} in {self.rounds} rounds; one "
                f"emitter's >= {HEIGHT_FLOOR:g}): two emitters at different depths")


def axial_profile(probes, centre: Centre, background: float) -> AxialProfile:
    """Judge rounds of the probes' ``probes`` (k, 2) counts per dwell (one calibrated axial
    sigma above the focus, then below) against ``centre``; ``background`` the counts per dwell
    the background gives."""
    n = np.asarray(probes, dtype=float).reshape(-1, 2)
    measured = n.shape[0]
    n = n[np.all(np.isfinite(n), axis=1)]
    k = n.shape[0]
    c = centre.counts - background
    if k == 0 or not c > 0:
        return AxialProfile(math.nan, math.inf, k, measured)
    mean = n.mean(axis=0)
    signal = mean - background
    var = (np.maximum(mean, 0.0) + centre.flicker_sq * np.maximum(signal, 0.0) ** 2) / k
    probe = 0.5 * (signal[0] + signal[1])
    height = 1.0 - probe / c
    var_h = 0.25 * (var[0] + var[1]) / c**2 + probe**2 * centre.counts_var / c**4
    return AxialProfile(float(height), float(math.sqrt(var_h)), k, measured)


#: :func:`axial_offset`: rounds measured at least and at most, and the offset's standard
#: deviation (axial sigmas) that ends the rounds early.
OFFSET_MIN_ROUNDS, OFFSET_MAX_ROUNDS = 2, 8
OFFSET_SD = 0.06
#: The most one correction moves (axial sigmas): the probes' own distance, beyond which the
#: two rates no longer bracket the peak.
OFFSET_LIMIT = PROBE_Z


@dataclass(frozen=True)
class AxialOffset:
    """Where the peak lies along z from the probes' centre, in calibrated axial sigmas (+: up,
    towards the probe above): ``offset`` and its standard deviation ``sd`` from ``rounds``
    rounds of the two probes."""

    offset: float
    sd: float
    rounds: int

    @property
    def decided(self) -> bool:
        """Whether more rounds are not needed (precise enough, or the rounds are spent)."""
        if self.rounds >= OFFSET_MAX_ROUNDS or not math.isfinite(self.offset):
            return True
        return self.rounds >= OFFSET_MIN_ROUNDS and self.sd <= OFFSET_SD

    @property
    def move(self) -> float:
        """The correction to make (axial sigmas): the offset when it is more than twice its
        standard deviation (0 otherwise, or without a finite offset), at most
        :data:`OFFSET_LIMIT` either way."""
        if not (math.isfinite(self.offset) and abs(self.offset) > 2.0 * self.sd):
            return 0.0
        return float(np.clip(self.offset, -OFFSET_LIMIT, OFFSET_LIMIT))


def axial_offset(probes, background) -> AxialOffset:
    """Estimate where the peak lies along z from rounds of the probes' ``probes`` (k, 2)
    counts per dwell (:data:`PROBE_Z` calibrated axial sigmas above the centre, then below;
    ``background`` the background's counts per dwell, one for both or (2,) one per probe: a
    neighbour's modelled light with it).

    For a Gaussian peak at offset x, the rates above background one probe distance a above
    and below are in the ratio exp(2 a x), so x = ln(s+ / s-) / (2 a): no amplitude or width
    is assumed beyond the calibrated axial sigma, and under a PSF that is not Gaussian along z
    the sign, and roughly the size, still hold. The counts' variance per probe is the larger
    of Poisson's and their scatter over the rounds (which carries the emitter's flicker)."""
    n = np.asarray(probes, dtype=float).reshape(-1, 2)
    n = n[np.all(np.isfinite(n), axis=1)]
    k = n.shape[0]
    if k == 0:
        return AxialOffset(math.nan, math.inf, 0)
    mean = n.mean(axis=0)
    signal = mean - background
    if not np.all(signal > 0):
        return AxialOffset(math.nan, math.inf, k)
    scatter = n.var(axis=0, ddof=1) if k > 1 else np.zeros(2)
    var = np.maximum(np.maximum(mean, 1.0), scatter) / k
    offset = math.log(signal[0] / signal[1]) / (2.0 * PROBE_Z)
    sd = math.sqrt(float(np.sum(var / signal**2))) / (2.0 * PROBE_Z)
    return AxialOffset(float(offset), float(sd), k)
