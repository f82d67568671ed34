"""An SNR that the calibrated photon counts cannot give is refused."""

from __future__ import annotations

import pytest

from find_plugin.core import Calibration
from find_plugin.core.parameters import resolve_parameters
from find_plugin.hardware import open_hardware
from find_plugin.loops import Ending, Status, focus
from find_plugin.loops.options import FocusOptions


def test_an_snr_the_calibrated_photons_cannot_give_is_refused_before_the_run():
    """2 photons per 10 µs dwell allow a shot-noise SNR of 1.4, not the assumed 20."""
    cal = Calibration(peak_rate_cps=200e3, background_cps=1100.0, dwell_s=1e-5)
    with pytest.raises(ValueError, match=r"snr 20 is above what the calibration allows.*"
                                         r"lengthen the dwell or lower the SNR"):
        resolve_parameters(cal, "paper", snr=20.0)
    assert resolve_parameters(cal, "paper", snr=2.0).snr == 2.0  # within the slack
    assert resolve_parameters(cal, "paper").snr == pytest.approx(cal.shot_noise_snr)


def test_counts_that_match_the_calibration_pass():
    hw = open_hardware(seed=1)
    cal = Calibration(peak_rate_cps=200e3, background_cps=1100.0, dwell_s=2e-3)
    try:
        out = focus(hw.stage, hw.counter, cal, options=FocusOptions(snr=20.0, clock=hw.clock))
    finally:
        hw.close()
    assert out.status == Status.FOCUSED and out.ending is Ending.FOCUSED
