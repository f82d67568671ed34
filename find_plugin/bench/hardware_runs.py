"""One focusing run through the real drivers and emulators, and what a user would know for it.

Each run builds a fresh simulated microscope with one emitter (its brightness and background set
by a :class:`Condition`), starts the stage at a distance r0 (in true PSF sigmas) from it in a
random direction, gives the method only a user's knowledge (:func:`user_knowledge`: a
calibration with errors, an SNR that is off or not given, no start distance) and runs it through
:func:`~find_plugin.loops.focus.focus` (or the raster baseline) on the E-727 and SR400 emulators
over the in-process adapter, on the simulated clock. The run's trace (the focus position after
every measurement, judged against the simulator's truth, and the simulated time) is returned for
the metrics. Positions in µm, rates in counts/s, times in s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core import Calibration
from ..core.methods import is_model_based
from ..core.parameters import resolve_parameters
from ..hardware import open_hardware
from ..loops import columns as C
from ..loops.focus import focus
from ..loops.loss import PAPER_ITERATION_MEASUREMENTS
from ..loops.options import FocusOptions
from ..loops.safety import SafeStage
from ..sim.microscope import SimulatedMicroscope
from ..sim.sample import PAPER_SIGMA_UM, Detector, Emitter, Sample
from ..sim.scenarios import Scenario
from .raster import RasterConfig, raster_refocus

CENTRE_UM = np.array([50.0, 50.0, 50.0])
DARK_CPS = 100.0
BOX_UM = 3.0  # bounding-box half size around the start
MAX_STEP_UM = 0.5


@dataclass(frozen=True)
class Condition:
    """An emitter and its noise: ``photons`` N at the peak and ``background`` B per dwell."""

    label: str
    photons: float
    background: float
    dwell_s: float
    budget: int  # measurements per run

    @property
    def snr(self) -> float:
        """Get the in-focus SNR per dwell, N / sqrt(N + B)."""
        return self.photons / math.sqrt(self.photons + self.background)

    @property
    def peak_rate_cps(self) -> float:
        """Get I_max (counts/s)."""
        return self.photons / self.dwell_s

    @property
    def background_rate_cps(self) -> float:
        """Get the background plus dark rate (counts/s)."""
        return self.background / self.dwell_s


def snr_condition(snr: float, budget: int, dwell_s: float = 10e-3) -> Condition:
    """Return the background-dominated condition of in-focus SNR ``snr`` (B = 4 N per dwell:
    the noise is nearly independent of the intensity, as in the paper's noise model)."""
    photons = 5.0 * snr**2
    return Condition(f"SNR {snr:g}", photons, 4.0 * photons, dwell_s, budget)


def photon_condition(photons: float, budget: int, dwell_s: float = 1e-3,
                     background_cps: float = 1100.0) -> Condition:
    """Return the shot-noise condition with ``photons`` at the peak per dwell on a typical
    background (1 kcps laser background + 100 cps dark counts)."""
    return Condition(f"N {photons:g}", photons, background_cps * dwell_s, dwell_s, budget)


def scenario(condition: Condition, r0: float, seed: int) -> Scenario:
    """Return the one-emitter scenario of ``condition``, starting r0 true sigmas away."""
    rng = np.random.default_rng([seed, 11])
    sigma = np.array(PAPER_SIGMA_UM)
    emitter = Emitter(CENTRE_UM.copy(), condition.peak_rate_cps, PAPER_SIGMA_UM, name="E")
    background = max(condition.background_rate_cps - DARK_CPS, 0.0)
    sample = Sample([emitter], background, Detector(dark_cps=min(DARK_CPS,
                                                                 condition.background_rate_cps)),
                    None, seed=seed)
    u = rng.standard_normal(3)
    start = CENTRE_UM + sigma * u / np.linalg.norm(u) * r0
    return Scenario("bench-hardware", seed, sample, [emitter], start, condition.dwell_s,
                    condition.label, target_snr=condition.snr,
                    coarse_positions_um=start[None, :].copy())


@dataclass(frozen=True)
class UserKnowledge:
    """What the method is told: a calibration (with its errors) and an SNR (None: not given)."""

    calibration: Calibration
    snr: float | None


def user_knowledge(condition: Condition, rng: np.random.Generator, *, spread: float = 0.1,
                   snr_spread: float = 0.3, give_snr: bool = False,
                   background_dwells: int = 100) -> UserKnowledge:
    """Return a user's knowledge: I_max and each sigma off by a factor in [1 - spread,
    1 + spread], the background measured in ``background_dwells`` dwells (Poisson error), and
    the SNR off by a factor in [1 - snr_spread, 1 + snr_spread] when ``give_snr``."""
    sigma = np.array(PAPER_SIGMA_UM) * rng.uniform(1 - spread, 1 + spread, 3)
    peak = condition.peak_rate_cps * rng.uniform(1 - spread, 1 + spread)
    bg_counts = rng.poisson(condition.background * background_dwells)
    background = bg_counts / background_dwells / condition.dwell_s
    cal = Calibration(sigma_um=tuple(sigma), peak_rate_cps=peak, background_cps=background,
                      dwell_s=condition.dwell_s)
    snr = condition.snr * rng.uniform(1 - snr_spread, 1 + snr_spread) if give_snr else None
    return UserKnowledge(cal, snr)


@dataclass
class Run:
    """One run's trace: focus positions (normalised by the TRUE sigma, minus the emitter) after
    ``measurements[k]`` measurements at simulated ``times_s[k]``; the loop's own decision."""

    measurements: np.ndarray  # (K,)
    offsets: np.ndarray  # (K, 3)
    times_s: np.ndarray  # (K,)
    decided_at: int  # measurements when the loop declared "in zone" (-1: never)
    final_offset: np.ndarray  # where the stage was left (normalised, minus the emitter)
    elapsed_s: float

    def at(self, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return (offsets (len(grid), 3), times) of the last checkpoint at or before each
        measurement count of ``grid`` (a step function: the focus holds between checkpoints)."""
        k = np.searchsorted(self.measurements, grid, side="right") - 1
        k = np.clip(k, 0, len(self.measurements) - 1)
        return self.offsets[k], self.times_s[k]


def _microscope(sc: Scenario, seed: int, settle_tau_s: float) -> SimulatedMicroscope:
    return SimulatedMicroscope(sc, seed=seed, stage_settle_tau_s=settle_tau_s)


def focus_run(method: str, condition: Condition, r0: float, seed: int, *,
              settle_tau_s: float = 5e-3, stop_when_focused: bool = False,
              knowledge_kw: dict | None = None, method_kw: dict | None = None) -> Run:
    """Run ``method`` for ``condition.budget`` measurements (or until its own "focused" when
    ``stop_when_focused``) from r0 true sigmas; return its trace. ``knowledge_kw``: how wrong
    the user's calibration is (:func:`user_knowledge`); ``method_kw``: the method's own
    settings (:class:`~find_plugin.core.methods.Knowledge` fields, e.g. ``zone_probability``)."""
    sc = scenario(condition, r0, seed)
    know = user_knowledge(condition, np.random.default_rng([seed, 12]), **(knowledge_kw or {}))
    hw = open_hardware(microscope=_microscope(sc, seed, settle_tau_s))
    rows: list[dict] = []
    try:
        params = resolve_parameters(know.calibration, method, snr=know.snr,
                                    max_step_um=MAX_STEP_UM, **(method_kw or {}))
        out = focus(hw.stage, hw.counter, know.calibration, params, FocusOptions(
            max_measurements=condition.budget, bounding_box_um=BOX_UM,
            stop_when_focused=stop_when_focused, lost_threshold=None, on_row=rows.append,
            clock=hw.clock))
    finally:
        hw.close()
    return _trace(rows, out, stop_when_focused)


def _trace(rows: list[dict], out, stopped: bool) -> Run:
    """Return the run's trace; a run that stops at its own "focused" ends with a checkpoint at
    its last measurement where it left the stage (the check's polished focus): its claim is
    judged there, and it holds that focus for the rest of the budget."""
    sigma = np.array(PAPER_SIGMA_UM)
    m = np.array([r[C.MEASUREMENTS] for r in rows], dtype=int)
    # where the loop would leave the stage: a model-based method's estimate (it finishes with a
    # move there), else the focus
    pos = np.array([[r[C.EST_X], r[C.EST_Y], r[C.EST_Z]] if np.isfinite(r[C.EST_X]) else
                    [r[C.X], r[C.Y], r[C.Z]] for r in rows], dtype=float)
    t = np.array([r[C.ELAPSED] for r in rows], dtype=float)
    it = np.array([r[C.ITERATION] for r in rows], dtype=int)
    if stopped:  # the claim (if any) is the run's end, where it left the stage
        m = np.append(m, int(out.measurements))
        pos = np.vstack([pos, np.asarray(out.final_um, dtype=float)])
        t = np.append(t, float(out.elapsed_s))
        decided = int(out.measurements) if out.status == "focused" else -1
    else:
        decided = int(m[np.flatnonzero(it == out.t_focus)[0]]) if out.t_focus >= 0 else -1
    return Run(m, (pos - CENTRE_UM) / sigma, t, decided,
               (np.asarray(out.final_um) - CENTRE_UM) / sigma, float(out.elapsed_s))


def raster_run(config: RasterConfig, condition: Condition, r0: float, seed: int, *,
               settle_tau_s: float = 5e-3) -> Run:
    """Run one raster refocus (``config``) from r0 true sigmas; return its trace."""
    sc = scenario(condition, r0, seed)
    know = user_knowledge(condition, np.random.default_rng([seed, 12]))
    hw = open_hardware(microscope=_microscope(sc, seed, settle_tau_s))
    checkpoints: list[tuple[int, np.ndarray, float]] = []
    try:
        t0 = hw.clock.now()
        safe = SafeStage.around(hw.stage, hw.stage.target_um(), BOX_UM, MAX_STEP_UM)
        final = raster_refocus(safe, hw.counter, know.calibration, config,
                               on_checkpoint=lambda k, p: checkpoints.append(
                                   (k, p, hw.clock.now() - t0)))
        elapsed = hw.clock.now() - t0
    finally:
        hw.close()
    sigma = np.array(PAPER_SIGMA_UM)
    m = np.array([c[0] for c in checkpoints])
    offsets = (np.array([c[1] for c in checkpoints]) - CENTRE_UM) / sigma
    times = np.array([c[2] for c in checkpoints])
    # a raster always reports its fitted position when it ends: that is its decision
    return Run(m, offsets, times, int(m[-1]), (final - CENTRE_UM) / sigma, float(elapsed))


def survey_emitter_run(method: str, seed: int, k: int, settle_tau_s: float = 5e-3) -> dict:
    """Focus on emitter ``k`` of the paper's survey (I_max 25-250 kcps and SNR 5-50 at 10 ms,
    drawn as :func:`~find_plugin.sim.field.random_field` does), starting U[0.5, 2] true sigmas
    from it, told only the nominal calibration: I_max 200 kcps, the paper's sigma +-10 %, the
    measured background and (FiND-6) the design SNR 10, the paper's own choice. As in
    :func:`~find_plugin.loops.survey.survey`: a model-based method fits each emitter's
    amplitude with the wide prior of unknown brightness (``amplitude_sd`` 1) and runs until it
    declares "focused" or max(26 iterations, 156 measurements); FiND-6, whose in-zone test
    needs the emitter's own I_max, runs its 26 iterations (182 measurements) and is graded
    where it ends."""
    from ..sim.field import random_field

    rng = np.random.default_rng([seed, 31, k])
    emitter = random_field(1, ((50, 50), (50, 50), (50, 50)), rng, reference_dwell_s=0.01,
                           background_cps=1000.0, dark_cps=DARK_CPS)[0]
    sigma = np.array(PAPER_SIGMA_UM)
    u = rng.standard_normal(3)
    start = emitter.position_um + sigma * u / np.linalg.norm(u) * rng.uniform(0.5, 2.0)
    sample = Sample([emitter], 1000.0, Detector(dark_cps=DARK_CPS), None, seed=seed * 7 + k)
    sc = Scenario("bench-survey", seed, sample, [emitter], start, 0.01, "survey emitter",
                  coarse_positions_um=start[None, :].copy())
    cal = Calibration(sigma_um=tuple(sigma * rng.uniform(0.9, 1.1, 3)), peak_rate_cps=200e3,
                      background_cps=rng.poisson(1.1 * 100) / 100 / 0.01, dwell_s=0.01)
    hw = open_hardware(microscope=_microscope(sc, seed * 7 + k, settle_tau_s))
    rows: list[dict] = []
    try:
        model_based = is_model_based(method)
        params = resolve_parameters(cal, method, snr=None if model_based else 10.0,
                                    max_step_um=MAX_STEP_UM,
                                    **({"amplitude_sd": 1.0} if model_based else {}))
        out = focus(hw.stage, hw.counter, cal, params, FocusOptions(
            max_measurements=max(26 * PAPER_ITERATION_MEASUREMENTS, 156)
            if model_based else 26 * PAPER_ITERATION_MEASUREMENTS,
            stop_when_focused=model_based, bounding_box_um=BOX_UM, lost_threshold=None,
            on_row=rows.append, clock=hw.clock))
    finally:
        hw.close()
    truth = emitter.position_um
    in_zone = bool(np.linalg.norm((out.final_um - truth) / sigma) <= math.sqrt(0.2))
    if not model_based:  # graded where its 26 iterations end
        return {"focused": in_zone, "iterations_to_focus": 26 if in_zone else math.inf,
                "measurements_to_focus": out.measurements if in_zone else math.inf,
                "seconds": out.elapsed_s}
    focused = bool(out.focused and in_zone)
    at = [r[C.MEASUREMENTS] for r in rows if r[C.ITERATION] == out.t_focus]
    spent = at[0] if focused and at else math.inf
    return {"focused": focused,  # iterations: of the paper's, 7 measurements each
            "iterations_to_focus": math.ceil(spent / PAPER_ITERATION_MEASUREMENTS)
            if focused and at else math.inf,
            "measurements_to_focus": spent,
            "seconds": out.elapsed_s}
