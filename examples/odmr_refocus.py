"""A user's own measurement with find-plugin keeping the emitter in focus beside it.

A simulated ODMR-like sweep: the photon rate at each microwave frequency is what the counter
measures at the stage's position (so it falls when the emitter drifts out of focus) times the
ODMR contrast, 1 - C L(f) (a Lorentzian dip at 2.87 GHz). The sample is the simulator's "drift"
scenario (an NV drifting 5 nm/s laterally plus a random walk). With ``refocus`` on, the sweep
runs inside :class:`find_plugin.loops.track.KeepFocused`: between two points it re-focuses
every ``every_s`` simulated seconds or when the rate drops under ``below`` of the rate after
the last focus, pausing the sweep meanwhile; off, the focus is found once at the start.

Run it headless (compares both over a long simulated run)::

    python examples/odmr_refocus.py --duration 300

or as a PyMeasure Procedure (``OdmrSweepProcedure``) in a ManagedWindow or Worker.
"""

from __future__ import annotations

import argparse

import numpy as np
from pymeasure.experiment import BooleanParameter, FloatParameter, IntegerParameter, Procedure

from find_plugin.hardware import open_hardware
from find_plugin.loops.options import FocusOptions
from find_plugin.loops.track import REFOCUS_ITERATIONS, KeepFocused, refocus
from find_plugin.sim.scenarios import scenario_calibration

CENTRE_HZ, WIDTH_HZ, CONTRAST = 2.87e9, 8e6, 0.15


def odmr_contrast(f_hz: np.ndarray) -> np.ndarray:
    """Return 1 - C L(f): the fraction of the photon rate left at microwave frequency f."""
    x = (np.asarray(f_hz, dtype=float) - CENTRE_HZ) / (WIDTH_HZ / 2)
    return 1.0 - CONTRAST / (1.0 + x**2)


def odmr_run(duration_s: float = 300.0, refocus_on: bool = True, every_s: float = 10.0,
             below: float = 0.7, points: int = 51, dwell_s: float = 0.02, seed: int = 1,
             on_point=None, should_stop=lambda: False) -> dict:
    """Sweep for ``duration_s`` simulated seconds; return per sweep the mean rate normalised
    to the in-focus peak rate (divided by the ODMR contrast), and the number of re-focuses."""
    hw = open_hardware(scenario="drift", seed=seed)
    try:
        cal = scenario_calibration(hw.microscope.scenario)
        peak = cal.peak_rate_cps
        freqs = np.linspace(CENTRE_HZ - 30e6, CENTRE_HZ + 30e6, points)
        sweeps: list[float] = []
        t0 = hw.clock.now()
        options = FocusOptions(max_iterations=REFOCUS_ITERATIONS, clock=hw.clock)
        keep = KeepFocused(hw.stage, hw.counter, cal, every_s=every_s if refocus_on else None,
                           below=below if refocus_on else None, options=options)
        if not refocus_on:  # focused once, at the start
            refocus(hw.stage, hw.counter, cal, options=options)
            keep.refocus_first = False
        with keep:
            while hw.clock.now() - t0 < duration_s and not should_stop():
                rates = []
                for f in freqs:
                    # the user's own point: here the counter, shaped by the ODMR contrast
                    rate = hw.counter.rate_cps(dwell_s) * float(odmr_contrast(f))
                    rates.append(rate)
                    if on_point is not None:
                        on_point(hw.clock.now() - t0, f, rate)
                    keep.check(rate / float(odmr_contrast(f)))
                sweeps.append(float(np.mean(np.array(rates) / odmr_contrast(freqs))) / peak)
        return {"sweep_intensity": sweeps, "refocuses": keep.refocuses,
                "duration_s": float(hw.clock.now() - t0)}
    finally:
        hw.close()


class OdmrSweepProcedure(Procedure):
    """A user's ODMR-like sweep on the simulator, with or without find-plugin refocusing."""

    duration = FloatParameter("Duration", units="s", default=300.0, minimum=1.0)
    refocus = BooleanParameter("Keep focused", default=True)
    every = FloatParameter("Refocus every", units="s", default=10.0, minimum=0.1)
    below = FloatParameter("Refocus below", default=0.7, minimum=0.01, maximum=0.99)
    points = IntegerParameter("Points", default=51, minimum=3)
    seed = IntegerParameter("Seed", default=1)

    DATA_COLUMNS = ["Time (s)", "Frequency (Hz)", "Rate (cps)"]

    def execute(self) -> None:
        def on_point(t, f, rate):
            self.emit("results", {"Time (s)": t, "Frequency (Hz)": f, "Rate (cps)": rate})

        odmr_run(float(self.duration), bool(self.refocus), float(self.every), float(self.below),
                 int(self.points), seed=int(self.seed), on_point=on_point,
                 should_stop=self.should_stop)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=300.0)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    for on in (False, True):
        out = odmr_run(args.duration, refocus_on=on, seed=args.seed)
        s = np.array(out["sweep_intensity"])
        print(f"refocus {'on ' if on else 'off'}: {len(s)} sweeps in {out['duration_s']:.0f} s, "
              f"{out['refocuses']} re-focus; intensity first {s[0]:.3f}, last {s[-1]:.3f}, "
              f"mean {s.mean():.3f}, min {s.min():.3f}")


if __name__ == "__main__":
    main()
