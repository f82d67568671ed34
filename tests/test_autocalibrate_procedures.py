"""Auto-calibration used by the procedures, through the real drivers and emulators."""

import numpy as np
import pytest

from find_plugin.core import PAPER_SIGMA_UM
from find_plugin.procedures.focus import FocusProcedure
from find_plugin.procedures.headless import run_headless
from find_plugin.sim.scenarios import make_scenario


def test_focus_procedure_auto_calibrates_then_focuses(tmp_path):
    # start from deliberately wrong calibration values: the auto-calibration must replace them
    proc = FocusProcedure(auto_calibrate_first=True, seed=4, peak_rate=50e3, background=0.0,
                          sigma_x=0.2, sigma_y=0.2, sigma_z=0.5, snr=5.0)
    path = run_headless(proc, tmp_path, progress=False)
    cal = proc.auto_calibration
    assert cal is not None
    truth = make_scenario("default", 4)
    emitter = truth.emitters[0]
    np.testing.assert_allclose(cal.sigma_um, PAPER_SIGMA_UM, rtol=0.10)
    assert cal.peak_rate_cps == pytest.approx(emitter.peak_rate_cps, rel=0.10)
    assert proc.auto_snr == pytest.approx(truth.target_snr, rel=0.15)
    # the default keeps its photon-count model: the measured calibration's counts, not the SNR
    params = proc.run_parameters()
    assert params.knowledge.snr is None
    assert params.knowledge.photons == pytest.approx(cal.photons_at_peak)
    assert proc.snr_used == pytest.approx(cal.shot_noise_snr)
    assert proc.outcome.focused
    assert "SNR used" in path.read_text()
