"""Auto-calibration through the Stage and Counter interfaces (µm, counts/s, s).

Measures what FiND needs when a parameter is "auto": the background rate, the PSF sigma per
axis, the peak rate I_max above background and the SNR per dwell, and returns a core
:class:`~find_plugin.core.Calibration` (the theory then sets delta and lambda). The stage must
start within about one sigma of the emitter (e.g. after a coarse focus).

Sequence and cost (defaults; one measurement = one dwell of ``dwell_s``):

1. background: a trace of 100 periods of dwell/8 at ``background_offset_sigmas`` sigma_x beside
   the start (12.5 measurements);
2. three line scans x, then y, then z, 19 points over ± 2.5 sigma_guess each, each fitted with
   a Gaussian of fixed offset (the background) — the PSF is separable, so a line scan taken off
   focus in the other axes still gives the right centre and sigma; after each scan the stage
   moves to the fitted centre (57 measurements); a line whose fitted sigma differs from the
   guess by more than ``rescan_tolerance`` (25 %) is scanned once more with the fitted width
   (19 more measurements each);
3. in-focus trace: 800 periods of dwell/8 at the fitted focus: I_max = mean - background,
   SNR = I_max / std, the std scaled to one full dwell by 1/sqrt(8) (white noise such as shot
   noise; slower fluctuations are underestimated; 100 measurements). Total 169.5 measurements;
   statistical errors (200 photons at the peak per dwell): I_max 1 %, SNR 2.5 %, sigma 3 %.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core import PAPER_SIGMA_UM, Calibration
from ..core.fitting import LineFit, fit_gaussian_line, trace_statistics
from ..instruments.interfaces import Counter, Stage

AXES = ("x", "y", "z")


class AutoCalibrationError(RuntimeError):
    """Auto-calibration failed; ``axis`` and ``value`` say where and what (µm or counts/s)."""

    def __init__(self, message: str, axis: str | None = None, value: float | None = None
                 ) -> None:
        super().__init__(message)
        self.axis = axis
        self.value = value


@dataclass(frozen=True)
class AutoCalibrationResult:
    """Everything auto-calibration measured."""

    calibration: Calibration
    snr: float  # I_max / noise std for one dwell
    noise_cps: float  # std of one full-dwell rate sample (counts/s)
    focus_um: np.ndarray  # fitted emitter position (x, y, z) in µm
    line_fits: tuple[LineFit, LineFit, LineFit]
    measurements: float  # total dwell-equivalents used


def _move(stage: Stage, position_um: np.ndarray, timeout_s: float,
          should_stop: Callable[[], bool] | None) -> None:
    stage.move_to_um(position_um)
    if not stage.wait_on_target(timeout_s, should_stop):
        raise AutoCalibrationError(f"stage not on target within {timeout_s} s at "
                                   f"{np.round(position_um, 4).tolist()} µm")


def _check_inside(stage: Stage, points_um: np.ndarray, axis: str) -> None:
    lower, upper = (np.asarray(v, dtype=float) for v in stage.limits_um())
    if np.any(points_um < lower) or np.any(points_um > upper):
        raise AutoCalibrationError(
            f"the {axis} line scan leaves the travel range {lower.tolist()}..{upper.tolist()} µm",
            axis=axis, value=float(points_um[:, AXES.index(axis)].max()))


def _line_scan(stage: Stage, counter: Counter, centre: np.ndarray, i: int, offsets_um,
               dwell: float, background: float, timeout_s: float,
               should_stop: Callable[[], bool] | None) -> LineFit:
    axis = AXES[i]
    pts = np.repeat(centre[None, :], len(offsets_um), axis=0)
    pts[:, i] = centre[i] + offsets_um
    _check_inside(stage, pts, axis)
    rates = np.empty(len(offsets_um))
    for j, p in enumerate(pts):
        if should_stop is not None and should_stop():
            raise AutoCalibrationError("auto-calibration stopped", axis=axis)
        _move(stage, p, timeout_s, should_stop)
        rates[j] = counter.rate_cps(dwell)
    fit = fit_gaussian_line(pts[:, i], rates, offset=background)
    c, s, a = float(fit.centre[0]), float(fit.sigma[0]), float(fit.amplitude[0])
    half = float(np.max(np.abs(offsets_um)))
    if not (np.isfinite(c) and abs(c - centre[i]) <= half and a > 0 and 0 < s < 2 * half):
        raise AutoCalibrationError(
            f"no emitter found in the {axis} line scan (fit centre {c:.4g} µm, sigma "
            f"{s:.4g} µm, amplitude {a:.4g} cps)", axis=axis, value=c)
    return fit


def autocalibrate_detailed(
    stage: Stage,
    counter: Counter,
    dwell_s: float = 1e-3,
    sigma_guess_um=PAPER_SIGMA_UM,
    points_per_line: int = 19,
    span_sigmas: float = 2.5,
    trace_periods: int = 800,
    background_periods: int = 100,
    periods_per_dwell: int = 8,
    background_offset_sigmas: float = 5.0,
    settle_timeout_s: float = 1.0,
    rescan_tolerance: float = 0.25,
    should_stop: Callable[[], bool] | None = None,
) -> AutoCalibrationResult:
    """Run the auto-calibration (see the module docstring) and return all its results."""
    if not dwell_s > 0:
        raise ValueError(f"dwell_s must be > 0 s, got {dwell_s!r}")
    guess = np.asarray(sigma_guess_um, dtype=float)
    if guess.shape != (3,) or np.any(~np.isfinite(guess)) or np.any(guess <= 0):
        raise ValueError(f"sigma_guess_um must be 3 values > 0 µm, got {sigma_guess_um!r}")
    if int(points_per_line) != points_per_line or points_per_line < 7:
        raise ValueError(f"points_per_line must be an integer >= 7, got {points_per_line!r}")
    if not span_sigmas > 0:
        raise ValueError(f"span_sigmas must be > 0, got {span_sigmas!r}")
    for name, v in (("trace_periods", trace_periods), ("background_periods", background_periods),
                    ("periods_per_dwell", periods_per_dwell)):
        if int(v) != v or v < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
    if trace_periods < 3 or background_periods < 3:
        raise ValueError("trace_periods and background_periods must be >= 3")
    dwell = float(counter.achieved_dwell_s(dwell_s))
    period = float(counter.achieved_dwell_s(dwell / periods_per_dwell))
    k = max(1, int(round(dwell / period)))
    start = np.asarray(stage.position_um(), dtype=float)
    measurements = 0.0

    # 1. background beside the emitter (try +x, then -x)
    lower, upper = (np.asarray(v, dtype=float) for v in stage.limits_um())
    aside = start.copy()
    aside[0] += background_offset_sigmas * guess[0]
    if aside[0] > upper[0]:
        aside[0] = start[0] - background_offset_sigmas * guess[0]
    if aside[0] < lower[0]:
        raise AutoCalibrationError("no room for the background position on x", axis="x",
                                   value=float(aside[0]))
    _move(stage, aside, settle_timeout_s, should_stop)
    background = float(np.mean(counter.trace_cps(int(background_periods), period)))
    measurements += background_periods * period / dwell

    # 2. line scans x, y, z
    centre = start.copy()
    fits = []
    offsets = np.linspace(-span_sigmas, span_sigmas, int(points_per_line))
    for i in range(3):
        width = float(guess[i])
        for attempt in range(2):
            fit = _line_scan(stage, counter, centre, i, offsets * width, dwell, background,
                             settle_timeout_s, should_stop)
            measurements += offsets.size
            c, s = float(fit.centre[0]), float(fit.sigma[0])
            if attempt == 0 and abs(s / width - 1.0) > rescan_tolerance:
                width = s  # the guess was off: rescan with the fitted width
                centre[i] = c
                continue
            break
        centre[i] = c
        fits.append(fit)

    # 3. in-focus trace
    _move(stage, centre, settle_timeout_s, should_stop)
    trace = counter.trace_cps(int(trace_periods), period)
    measurements += trace_periods * period / dwell
    try:
        st = trace_statistics(trace, background, periods_per_dwell=k)
    except ValueError as exc:
        raise AutoCalibrationError(str(exc), value=float(np.mean(trace))) from None
    sigma = tuple(float(f.sigma[0]) for f in fits)
    cal = Calibration(sigma_um=sigma, peak_rate_cps=st.peak_rate_cps, background_cps=background,
                      dwell_s=dwell)
    return AutoCalibrationResult(calibration=cal, snr=st.snr, noise_cps=st.noise_cps,
                                 focus_um=centre, line_fits=tuple(fits),
                                 measurements=measurements)


def autocalibrate(stage: Stage, counter: Counter, **kwargs) -> Calibration:
    """Return the core Calibration from :func:`autocalibrate_detailed` (same arguments)."""
    return autocalibrate_detailed(stage, counter, **kwargs).calibration
