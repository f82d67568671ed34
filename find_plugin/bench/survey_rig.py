"""What every part of ``bench survey`` shares: the user's calibration, the focus settings,
the simulated hardware of a field and a survey of a list written to its CSV (see
:mod:`.survey`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core import Calibration
from ..loops.discover import survey_order
from ..loops.emitters import EmitterTarget
from ..loops.options import SurveyOptions
from ..loops.survey import DEFAULT_METHOD, survey
from ..loops.survey_csv import SurveyCsv
from .hardware_runs import Condition, user_knowledge

#: The user's nominal emitter (I_max 200 kcps at a 10 ms dwell on the 1.1 kcps background)
#: from which each run draws the calibration a user would have (:func:`user_calibration`).
NOMINAL = Condition("survey nominal", 2000.0, 11.0, 10e-3, 0)


def user_calibration(seed: int) -> Calibration:
    """Return a user's calibration for the runs of ``seed``: each sigma off by up to +-10 %,
    I_max the nominal one +-10 % (every emitter's own is fitted), the background measured in
    100 dwells (:func:`~find_plugin.bench.hardware_runs.user_knowledge`)."""
    return user_knowledge(NOMINAL, np.random.default_rng([seed, 41])).calibration


#: the discovery scan covers the field plus this margin (µm) on every side: the sample drifts
#: ~0.9 µm per axis during a 40 x 40 µm scan, carrying emitters near the edges out of it
SCAN_MARGIN_UM = 1.0
#: focus settings of every survey here: the paper's fixed FiND parameters, run longer than its
#: 30 iterations (and averaged over the last 20) because with a nominal I_max of 200 kcps the
#: dimmest emitters (25 kcps) see an eight times weaker gradient and converge in ~40 iterations
FOCUS = {"max_iterations": 50, "n_average": 20}


def open_field(scenario, seed: int):
    """Open the simulated hardware of ``scenario`` (the real drivers on the emulators)."""
    from ..hardware import open_hardware

    return open_hardware(scenario=scenario, seed=seed)


def run_listed_survey(hw, targets, csv_path: Path, metadata: dict, calibration: Calibration,
                      method: str = DEFAULT_METHOD, **kw):
    """Survey ``targets`` with ``calibration`` and ``method`` (``kw``: SurveyOptions fields);
    return the SurveyOutcome and the survey's start on the clock (s)."""
    csv_path.unlink(missing_ok=True)  # a fresh file: SurveyCsv appends to an existing one
    writer = SurveyCsv(csv_path, metadata=metadata)
    t0 = hw.clock.now()  # the survey's own t0: the simulated clock moves only with I/O
    out = survey(hw.stage, hw.counter, calibration, targets, method, SurveyOptions(
        clock=hw.clock, on_row=writer.write, **{**FOCUS, **kw}))
    return out, t0


def listed_targets(scenario, positions_um: np.ndarray) -> list[EmitterTarget]:
    """Targets in a snake route through ``positions_um`` (listed at one time)."""
    order = survey_order(positions_um[:, :2], np.zeros(len(positions_um)))
    return [EmitterTarget(scenario.emitters[k].name, tuple(positions_um[k]), int(k))
            for k in order]
