"""A fast, batched Monte-Carlo of tracking in normalised units (no drivers, no emulators).

It runs any registered tracking method's core Focuser (ask/tell) on N runs at once against
the bench's emitter: Poisson counts of ``photons`` at the peak on ``background``, the true PSF
widths and I_max off the calibrated ones by up to +-10 % per run, a drift of constant velocity
along a random direction plus a random walk, optionally a creep step, blinking (a telegraph
process, the on-fraction of every dwell integrated exactly up to one switch per dwell) and
bleaching. One measurement takes ``dt_s`` (dwell, settle and communication: ~26 ms through the
real drivers at the bench's SNR-25 dwell of 3.14 ms). ``bench tracking`` uses it for the
tracking bound's companion figures and the tests for the blink model; the product's loop
through the real drivers is what ``bench tracking``'s main tables measure.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.methods import Knowledge, make_method

SIGMA_UM = np.array([0.12, 0.10, 0.37])


@dataclass
class Conditions:
    """One tracking condition (rates per second, lengths in nm)."""

    speed_nm_s: float = 5.0
    walk_nm_sqrt_s: float = 1.0
    photons: float = 630.0
    background: float = 3.4
    dwell_s: float = 3.14e-3
    dt_s: float = 0.026
    off_rate: float = 0.0  # on -> off, 1/s
    on_rate: float = 0.0  # off -> on, 1/s
    bleach_s: float = np.inf  # the emitter bleaches at this time
    step_nm: float = 0.0  # a creep jump of this length along a random direction ...
    step_s: float = np.inf  # ... at this time
    miscalibration: float = 0.1  # I_max and each sigma off by up to this fraction
    start_error: float = 0.05  # the start (a focus) off the emitter by this sd per axis (sigma)


def _telegraph_dwell(on, off_rate, on_rate, dwell, rng):
    """Return (on-fraction of the dwell, state at its end) from the state at its start."""
    rate = np.where(on, off_rate, on_rate)
    t1 = rng.exponential(1.0, on.shape) / np.maximum(rate, 1e-300)
    switch = t1 < dwell
    frac = np.where(on, np.where(switch, t1 / dwell, 1.0),
                    np.where(switch, 1.0 - t1 / dwell, 0.0))
    return frac, np.where(switch, ~on, on)


def _telegraph_gap(on, off_rate, on_rate, gap, rng):
    """Advance the two-state process over ``gap`` seconds (exact transition probabilities)."""
    k = off_rate + on_rate
    if k <= 0:
        return on
    p_on_inf = on_rate / k
    decay = np.exp(-k * gap)
    p_on = np.where(on, p_on_inf + (1 - p_on_inf) * decay, p_on_inf * (1 - decay))
    return rng.random(on.shape) < p_on


def simulate(method: str, cond: Conditions, n_runs: int = 16, duration_s: float = 60.0,
             seed: int = 0, knowledge: Knowledge | None = None, build=None, **options
             ) -> dict:
    """Track for ``duration_s`` in ``n_runs`` runs; return per-axis RMS errors (nm, after the
    first 10 %), the mean true intensity at the focus, its mean while the emitter is on, and
    the (K, N, 3) normalised errors. ``build(knowledge) -> Method`` replaces the registered
    method (e.g. a tracker with other options)."""
    rng = np.random.default_rng(seed)
    know = knowledge or Knowledge(photons=cond.photons, background=cond.background)
    m = build(know) if build is not None else make_method(method, know, **options)
    k_meas = int(round(duration_s / cond.dt_s))
    mis = cond.miscalibration
    width = 1.0 + rng.uniform(-mis, mis, (n_runs, 3))  # true sigma / calibrated sigma
    amp = 1.0 + rng.uniform(-mis, mis, n_runs)  # true I_max / calibrated I_max
    direction = rng.standard_normal((n_runs, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    sigma_nm = SIGMA_UM * 1e3
    vel = direction * cond.speed_nm_s / sigma_nm * cond.dt_s  # calibrated sigma per measurement
    walk = cond.walk_nm_sqrt_s * np.sqrt(cond.dt_s) / sigma_nm
    step_dir = rng.standard_normal((n_runs, 3))
    step_dir /= np.linalg.norm(step_dir, axis=1, keepdims=True)
    step = step_dir * cond.step_nm / sigma_nm
    truth = rng.normal(0.0, cond.start_error, (n_runs, 3))  # a focus to start from
    focuser = m.focuser(truth * 0.0, keep_trajectory=False)
    blinking = cond.off_rate > 0
    on = (rng.random(n_runs) < cond.on_rate / (cond.on_rate + cond.off_rate) if blinking
          else np.ones(n_runs, bool))
    per_iteration = m.stencil.n_points + (1 if m.wants_centre else 0)
    k_it = max(1, k_meas // per_iteration)
    errors = np.empty((k_it, n_runs, 3))
    on_log = np.empty((k_it, n_runs), bool)
    stepped = False
    for k in range(k_it):
        t = k * per_iteration * cond.dt_s
        if not stepped and t >= cond.step_s:
            truth = truth + step
            stepped = True
        x = focuser.ask()
        g = np.exp(-0.5 * np.sum(((x - truth[:, None]) / width[:, None]) ** 2, axis=2))
        if blinking:
            frac, on_end = _telegraph_dwell(on, cond.off_rate, cond.on_rate, cond.dwell_s, rng)
        else:
            frac, on_end = np.ones(n_runs), on
        if t >= cond.bleach_s:
            frac = np.zeros(n_runs)
        counts = rng.poisson(cond.photons * (amp * frac)[:, None] * g + cond.background)
        focuser.tell((counts - cond.background) / cond.photons)
        on_log[k] = frac > 0.999
        if blinking:  # the points of one iteration share one blink state (a short one)
            on = _telegraph_gap(on_end, cond.off_rate, cond.on_rate,
                                per_iteration * cond.dt_s - cond.dwell_s, rng)
        for _ in range(per_iteration):
            truth = truth + vel + rng.normal(0.0, 1.0, (n_runs, 3)) * walk
        errors[k] = focuser.position - truth
    k_meas = k_it
    steady = errors[k_meas // 10:]
    true_u = steady / width[None]
    intensity = np.exp(-0.5 * np.sum(true_u**2, axis=2))
    per_run_rms = np.sqrt(np.mean(steady**2, axis=0)) * sigma_nm  # (N, 3)
    on_steady = on_log[k_meas // 10:]
    return {"rms_nm": np.sqrt(np.mean(per_run_rms**2, axis=0)).tolist(),
            "per_run_rms_nm": per_run_rms,
            "mean_intensity": float(intensity.mean()),
            "per_run_intensity": intensity.mean(axis=0),
            "on_intensity": float(intensity[on_steady].mean()) if on_steady.any() else np.nan,
            "errors": errors}
