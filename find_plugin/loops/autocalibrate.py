"""Auto-calibration through the Stage and Counter interfaces (µm, counts/s, s).

Measures what FiND needs when a parameter is "auto": the background rate, the PSF sigma per
axis, the peak rate I_max above background and the SNR per dwell, and returns a core
:class:`~find_plugin.core.Calibration` (the theory then sets delta and lambda), together with
the measured line profiles and what they say about the PSF's shape
(:func:`~find_plugin.core.profile.analyse_profile`). The stage must start within about one
sigma of the emitter (e.g. after a coarse focus).

Sequence and cost (defaults; one measurement = one dwell of ``dwell_s``):

1. background: a trace of 100 periods of dwell/8 at ``background_offset_sigmas`` sigma_x beside
   the start (12.5 measurements);
2. line scans x, then y, then z (19, 19 and ``axial_points`` = 31 points over +- 2.5 sigma),
   each fitted with a Gaussian of fixed offset (the background) and Poisson weights, all scans
   of an axis pooled — the PSF is separable, so a line scan taken off focus in the other axes
   still gives the right centre and sigma; after each axis the stage moves to the fitted
   centre (69 measurements). An axis is scanned again (at most ``max_scans`` times, 19 or 31
   more measurements each), centred on the fit and over +- 2.5 fitted sigmas, while the fitted
   sigma differs from the scan's width by more than ``rescan_tolerance`` (25 %) or the scans
   do not yet reach ``tail_sigmas`` (1.5) fitted sigmas on both sides of the centre (the
   profile's tails), or the emitter's Gaussian explains less than :data:`DETECTION_CHI2` of
   chi-square over the background alone (a dim emitter: the same line again; after
   ``max_scans``: "no emitter found"). The scans stay inside the stage's limits (the
   bounding box of a :class:`~.safety.SafeStage`, and the travel): where a limit cuts a scan
   short, ``min_tail_sigmas`` (1.0) on that side is accepted; less is an error that names the
   limit (bounding box or travel) and what to change. Starting from the prior sigma (the guess),
   a PSF 3x wider than the guess (sigma_z 1 µm for a guess of 0.37 µm) takes 2-3 scans;
3. in-focus trace: 800 periods of dwell/8 at the fitted focus: I_max = mean - background,
   SNR = I_max / std, the std scaled to one full dwell by 1/sqrt(8) (white noise such as shot
   noise; slower fluctuations are underestimated; 100 measurements). Total 181.5 measurements;
   statistical errors (200 photons at the peak per dwell): I_max 1 %, SNR 2.5 %, sigma 3 %.
4. profiles: per axis the pooled scan (positions µm, rates cps), the Gaussian's centre and
   sigma, the split Gaussian's peak and asymmetry, the reduced chi-square, with the noise of
   the counts scaled by the excess noise the trace showed over Poisson (``noise_factor``).
   :attr:`AutoCalibrationResult.model_mismatch` says when the Gaussian does not describe a
   profile (thresholds in :mod:`find_plugin.core.profile`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core import Calibration
from ..core.fitting import LineFit, trace_statistics
from ..core.profile import PoissonFit, ProfileAnalysis, analyse_profile, fit_poisson_gaussian
from ..instruments.interfaces import Counter, Stage
from .options import AutoCalibrationOptions

AXES = ("x", "y", "z")
#: The chi-square an emitter's Gaussian must explain over the background alone: 5 sd, and
#: above the 99.9th percentile (~23) of what a scan of background alone gives a Gaussian fit.
DETECTION_CHI2 = 25.0


class AutoCalibrationError(RuntimeError):
    """Auto-calibration failed; ``axis`` and ``value`` say where and what (µm or counts/s),
    ``limit`` which stage limit stopped it ("bounding box", "travel" or None)."""

    def __init__(self, message: str, axis: str | None = None, value: float | None = None,
                 limit: str | None = None) -> None:
        super().__init__(message)
        self.axis = axis
        self.value = value
        self.limit = limit


@dataclass(frozen=True)
class AutoCalibrationResult:
    """Everything auto-calibration measured (µm, counts/s)."""

    calibration: Calibration
    snr: float  # I_max / noise std for one dwell
    noise_cps: float  # std of one full-dwell rate sample (counts/s)
    focus_um: np.ndarray  # fitted emitter position (x, y, z) in µm
    line_fits: tuple[LineFit, LineFit, LineFit]
    measurements: float  # total dwell-equivalents used
    profiles: tuple[ProfileAnalysis, ProfileAnalysis, ProfileAnalysis] | None = None
    noise_factor: float = 1.0  # in-focus noise variance / Poisson variance (>= 1)

    @property
    def peak_um(self) -> np.ndarray:
        """Get the (3,) peak of each axis' profile (split Gaussian), µm."""
        return np.array([p.peak for p in self.profiles or ()] or self.focus_um, dtype=float)

    @property
    def model_mismatch(self) -> str:
        """Get "" when the Gaussian describes every profile, else why not (one line)."""
        texts = [p.verdict(a, "axial" if a == "z" else "lateral")
                 for a, p in zip(AXES, self.profiles or (), strict=False)]
        return "; ".join(t for t in texts if t)

    @property
    def gaussian_fits(self) -> bool:
        """Get whether the Gaussian model fits every measured profile."""
        return not self.model_mismatch

    def profile_text(self, unit: str = "µm") -> str:
        """Return the profiles in one line (peak, sigma, asymmetry, misfit per axis)."""
        return "; ".join(p.describe(a, unit)
                         for a, p in zip(AXES, self.profiles or (), strict=False))


def _move(stage: Stage, position_um: np.ndarray, timeout_s: float,
          should_stop: Callable[[], bool] | None) -> None:
    stage.move_to_um(position_um)
    if not stage.wait_on_target(timeout_s, should_stop):
        raise AutoCalibrationError(f"stage not on target within {timeout_s} s at "
                                   f"{np.round(position_um, 4).tolist()} µm")


def _limits(stage: Stage, i: int) -> tuple[float, float, str, str]:
    """Return (low, high, what limits low, what limits high) of axis ``i``: "bounding box"
    where a SafeStage's box is tighter than the travel, else "travel"."""
    lower, upper = (np.asarray(v, dtype=float) for v in stage.limits_um())
    box_lo = getattr(stage, "box_lower_um", None)
    box_hi = getattr(stage, "box_upper_um", None)
    travel_lo = getattr(stage, "travel_lower_um", None)
    travel_hi = getattr(stage, "travel_upper_um", None)
    lo_by = ("bounding box" if box_lo is not None and travel_lo is not None
             and box_lo[i] > travel_lo[i] else "travel")
    hi_by = ("bounding box" if box_hi is not None and travel_hi is not None
             and box_hi[i] < travel_hi[i] else "travel")
    return float(lower[i]), float(upper[i]), lo_by, hi_by


def _limit_error(stage: Stage, i: int, need_lo: float, need_hi: float, fit_c: float,
                 fit_s: float, tail: float) -> AutoCalibrationError:
    """The error for a scan a stage limit cuts short: names the limit and what to change."""
    axis = AXES[i]
    lo, hi, lo_by, hi_by = _limits(stage, i)
    by = lo_by if need_lo < lo else hi_by
    bound = lo if need_lo < lo else hi
    what = (f"the {axis} line scan needs {need_lo:.3f}..{need_hi:.3f} µm ({tail:g} sigma_{axis} "
            f"= {tail * fit_s:.3g} µm on either side of the {axis} profile's centre "
            f"{fit_c:.3f} µm) but the {by} ends at {bound:.3f} µm")
    if by == "bounding box":
        box_lo, box_hi = stage.box_lower_um[i], stage.box_upper_um[i]  # type: ignore[attr-defined]
        mid = 0.5 * (box_lo + box_hi)
        need = max(need_hi - mid, mid - need_lo)
        hint = (f"enlarge the bounding box half-size (--box, 'Bounding box half-size') to at "
                f"least {math.ceil(need * 10) / 10:g} µm, or start closer to the emitter")
    else:
        hint = ("start further from the end of the stage travel (move the sample so that "
                "the emitter is not at the edge of the travel)")
    return AutoCalibrationError(f"{what}: {hint}", axis=axis, value=float(bound), limit=by)


def _scan_axis(stage: Stage, counter: Counter, centre: np.ndarray, i: int, width: float,
               guess: float, points: int, span: float, dwell: float, background: float,
               opts: dict, should_stop: Callable[[], bool] | None
               ) -> tuple[PoissonFit, np.ndarray, np.ndarray, int]:
    """Scan axis ``i`` through ``centre`` until the fit is settled (see the module docstring);
    return (fit, positions, rates, number of samples)."""
    lo, hi, _, _ = _limits(stage, i)
    start = float(centre[i])
    xs: list[float] = []
    ys: list[float] = []
    mid, w = start, float(width)
    fit = None
    for scan in range(int(opts["max_scans"])):
        a, b = max(mid - span * w, lo), min(mid + span * w, hi)
        if not b - a > 0:
            raise _limit_error(stage, i, mid - span * w, mid + span * w, mid, w, span)
        for x in np.linspace(a, b, int(points)):
            xs.append(float(x))
            ys.append(_rate_at(stage, counter, centre, i, float(x), dwell, opts, should_stop))
        fit = fit_poisson_gaussian(np.array(xs), np.array(ys), background, dwell)
        done, mid, w = _next_scan(stage, i, (lo, hi), fit, np.array(xs), start, guess,
                                  (mid, w), span, opts, last=scan + 1 >= opts["max_scans"])
        if done:
            break
    assert fit is not None
    _check_tails(stage, i, (lo, hi), fit, np.array(xs), opts)
    return fit, np.array(xs), np.array(ys), len(xs)


def _rate_at(stage: Stage, counter: Counter, centre: np.ndarray, i: int, x: float,
             dwell: float, opts: dict, should_stop: Callable[[], bool] | None) -> float:
    """Move to ``centre`` with axis ``i`` at ``x`` (µm) and count one dwell (counts/s)."""
    if should_stop is not None and should_stop():
        raise AutoCalibrationError("auto-calibration stopped", axis=AXES[i])
    p = centre.copy()
    p[i] = x
    _move(stage, p, opts["timeout"], should_stop)
    return float(counter.rate_cps(dwell))


def _next_scan(stage: Stage, i: int, limits: tuple[float, float], fit: PoissonFit,
               x: np.ndarray, start: float, guess: float, line: tuple[float, float],
               span: float, opts: dict, last: bool) -> tuple[bool, float, float]:
    """After a line scan: (settled, the next scan's centre, its width). A weak signal scans the
    same line again (the counts add up); no emitter, or tails the travel or the box cut off
    too short, is an AutoCalibrationError."""
    c, s = fit.centre, fit.sigma
    if not _emitter_found(fit, AXES[i], x, start, guess, line[1], span, last):
        return False, line[0], line[1]
    left, right = (c - x.min()) / s, (x.max() - c) / s
    settled = abs(s / line[1] - 1.0) <= opts["tolerance"] and s < 1.9 * (x.max() - x.min())
    if settled and min(left, right) >= opts["tail"]:
        return True, line[0], line[1]
    cut_lo = c - opts["tail"] * s < limits[0] + 1e-9
    cut_hi = c + opts["tail"] * s > limits[1] - 1e-9
    if settled and (left >= opts["tail"] or cut_lo) and (right >= opts["tail"] or cut_hi):
        if min(left, right) >= opts["min_tail"]:
            return True, line[0], line[1]  # as far as the limits allow
        raise _limit_error(stage, i, c - opts["min_tail"] * s, c + opts["min_tail"] * s,
                           c, s, opts["min_tail"])
    return False, float(np.clip(c, *limits)), float(s)


def _emitter_found(fit: PoissonFit, axis: str, x: np.ndarray, start: float, guess: float,
                   width: float, span: float, last: bool) -> bool:
    """Whether the line scan's fit is an emitter near the start; False for a weak one to scan
    again (not after the ``last`` scan); AutoCalibrationError when there is none."""
    c, s = fit.centre, fit.sigma
    found = (np.isfinite(c) and np.isfinite(s) and fit.amplitude > 0
             and s > (x.max() - x.min()) / 40 and abs(c - start) <= span * max(guess, width, s))
    if found and fit.detection < DETECTION_CHI2 and not last:
        return False
    if not found or fit.detection < DETECTION_CHI2:
        raise AutoCalibrationError(
            f"no emitter found in the {axis} line scan (fit centre {c:.4g} µm, sigma "
            f"{s:.4g} µm, amplitude {fit.amplitude:.4g} cps)", axis=axis, value=c)
    return True


def _check_tails(stage: Stage, i: int, limits: tuple[float, float], fit: PoissonFit,
                 x: np.ndarray, opts: dict) -> None:
    """The final profile must reach ``min_tail`` sigmas on both sides of its centre."""
    left, right = (fit.centre - x.min()) / fit.sigma, (x.max() - fit.centre) / fit.sigma
    if min(left, right) >= opts["min_tail"]:
        return
    lo, hi = limits
    need = opts["min_tail"] * fit.sigma
    if fit.centre - need < lo or fit.centre + need > hi:
        raise _limit_error(stage, i, fit.centre - need, fit.centre + need, fit.centre,
                           fit.sigma, opts["min_tail"])
    raise AutoCalibrationError(
        f"the {AXES[i]} profile did not settle in {opts['max_scans']} line scans (sigma "
        f"{fit.sigma:.4g} µm at {fit.centre:.4f} µm, its tails not reached): give a sigma "
        f"guess closer to the PSF's (--sigma) or start closer to the emitter",
        axis=AXES[i], value=fit.centre)


def _line_fit(fit: PoissonFit) -> LineFit:
    a = np.array
    rms = math.sqrt(fit.chi2 / fit.dof) if fit.dof > 0 else float("nan")
    return LineFit(a([fit.amplitude]), a([fit.centre]), a([fit.sigma]), a([fit.offset]),
                   a([rms]))


def autocalibrate_detailed(stage: Stage, counter: Counter,
                           options: AutoCalibrationOptions | None = None
                           ) -> AutoCalibrationResult:
    """Run the auto-calibration (see the module docstring and
    :class:`~.options.AutoCalibrationOptions`) and return all its results."""
    o = AutoCalibrationOptions() if options is None else options
    if not isinstance(o, AutoCalibrationOptions):
        raise TypeError(f"options must be AutoCalibrationOptions, got {type(o).__name__}")
    guess = np.asarray(o.sigma_guess_um, dtype=float)
    dwell_s, periods_per_dwell, should_stop = o.dwell_s, o.periods_per_dwell, o.should_stop
    settle_timeout_s, background_offset_sigmas = o.settle_timeout_s, o.background_offset_sigmas
    background_periods, trace_periods = o.background_periods, o.trace_periods
    dwell = float(counter.achieved_dwell_s(dwell_s))
    period = float(counter.achieved_dwell_s(dwell / periods_per_dwell))
    k = max(1, int(round(dwell / period)))
    start = np.asarray(stage.position_um(), dtype=float)
    measurements = 0.0

    # 1. background beside the emitter (try +x, then -x)
    lo_x, hi_x, lo_by, hi_by = _limits(stage, 0)
    aside = start.copy()
    aside[0] += background_offset_sigmas * guess[0]
    if aside[0] > hi_x:
        aside[0] = start[0] - background_offset_sigmas * guess[0]
    if aside[0] < lo_x:
        raise AutoCalibrationError(
            f"no room for the background position {background_offset_sigmas:g} sigma_x beside "
            f"the start on x: the {lo_by} and the {hi_by} are closer", axis="x",
            value=float(aside[0]), limit=lo_by)
    _move(stage, aside, settle_timeout_s, should_stop)
    background = float(np.mean(counter.trace_cps(int(background_periods), period)))
    measurements += background_periods * period / dwell

    # 2. line scans x, y, z
    opts = {"timeout": settle_timeout_s, "tolerance": o.rescan_tolerance,
            "tail": o.tail_sigmas, "min_tail": o.min_tail_sigmas, "max_scans": o.max_scans}
    centre = start.copy()
    fits, scans = [], []
    for i in range(3):
        points = o.axial_points if i == 2 else o.points_per_line
        fit, xs, ys, n = _scan_axis(stage, counter, centre, i, float(guess[i]), float(guess[i]),
                                    points, o.span_sigmas, dwell, background, opts,
                                    should_stop)
        measurements += n
        centre[i] = fit.centre
        fits.append(fit)
        scans.append((xs, ys))

    # 3. in-focus trace
    _move(stage, centre, settle_timeout_s, should_stop)
    trace = counter.trace_cps(int(trace_periods), period)
    measurements += trace_periods * period / dwell
    try:
        st = trace_statistics(trace, background, periods_per_dwell=k)
    except ValueError as exc:
        raise AutoCalibrationError(str(exc), value=float(np.mean(trace))) from None
    poisson_sd = math.sqrt(max(float(np.mean(trace)), 1.0 / dwell) / dwell)
    noise_factor = max(1.0, (st.noise_cps / poisson_sd) ** 2)

    # 4. the profiles' shape
    profiles = tuple(analyse_profile(xs, ys, background, dwell, noise_factor, seed=i)
                     for i, (xs, ys) in enumerate(scans))
    sigma = tuple(float(f.sigma) for f in fits)
    cal = Calibration(sigma_um=sigma, peak_rate_cps=st.peak_rate_cps, background_cps=background,
                      dwell_s=dwell)
    return AutoCalibrationResult(calibration=cal, snr=st.snr, noise_cps=st.noise_cps,
                                 focus_um=centre, line_fits=tuple(_line_fit(f) for f in fits),
                                 measurements=measurements, profiles=profiles,
                                 noise_factor=noise_factor)


def autocalibrate(stage: Stage, counter: Counter,
                  options: AutoCalibrationOptions | None = None) -> Calibration:
    """Return the core Calibration from :func:`autocalibrate_detailed` (same arguments)."""
    return autocalibrate_detailed(stage, counter, options).calibration
