"""The lateral PSF widths a survey learns from the emitters its ring test judged single, and
the prior they give the next emitter's fit (:mod:`.pair_fit`). Log-widths in calibrated
sigmas (0: the calibration's width). Pure numpy.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class WidthPrior:
    """The prior on an emitter's lateral widths: ``log_width`` (2,) the log of the widths in
    calibrated sigmas (0: the calibration), ``log_sd`` (2,) its standard deviation."""

    log_width: np.ndarray
    log_sd: np.ndarray


class WidthPopulation:
    """The lateral PSF widths a survey learns from the emitters it judged single.

    Each single emitter's fitted log-width (x, y) and its standard error are added; the prior
    for the next emitter is centred on their median, with a standard deviation that combines
    the emitters' true spread (the robust spread of the fits minus their own noise), the
    median's uncertainty and ``floor_sd`` (the PSF changes a little across a field). Before
    ``min_emitters`` fits the prior is the calibration's (widths 1, ``calibration_sd``).

    Only the latest ``window`` singles are kept (default :attr:`WINDOW`), so a survey's memory
    does not grow with its emitters, and the prior follows a PSF that changes slowly across a
    field.
    """

    #: The singles kept. Enough: the median of 200 fits is uncertain by 1.25 / sqrt(200) =
    #: 0.09 of their spread (a spread of 0.1 in log-width: 0.009, against ``floor_sd`` 0.03,
    #: adding 4 % to the prior's sd in quadrature); the spread from their median absolute
    #: deviation is uncertain by about 8 %. More singles would narrow the prior by less.
    WINDOW = 200

    def __init__(self, *, calibration_sd: float = 0.1, floor_sd: float = 0.03,
                 min_emitters: int = 3, window: int = WINDOW) -> None:
        if not (calibration_sd > 0 and floor_sd > 0):
            raise ValueError("calibration_sd and floor_sd must be > 0")
        if int(window) != window or window < max(int(min_emitters), 1):
            raise ValueError(f"window must be an integer >= min_emitters, got {window!r}")
        self.calibration_sd = float(calibration_sd)
        self.floor_sd = float(floor_sd)
        self.min_emitters = int(min_emitters)
        self._fits: deque[np.ndarray] = deque(maxlen=int(window))
        self._sds: deque[np.ndarray] = deque(maxlen=int(window))

    def __len__(self) -> int:
        return len(self._fits)

    def add(self, log_width, log_sd) -> None:
        """Add one single emitter's fitted log-widths (2,) and their standard errors (2,)."""
        w = np.asarray(log_width, dtype=float).reshape(2)
        s = np.asarray(log_sd, dtype=float).reshape(2)
        if np.all(np.isfinite(w)) and np.all(np.isfinite(s)) and np.all(s > 0):
            self._fits.append(w)
            self._sds.append(s)

    def prior(self) -> WidthPrior:
        """Return the width prior for the next emitter."""
        n = len(self._fits)
        if n < self.min_emitters:
            return WidthPrior(np.zeros(2), np.full(2, self.calibration_sd))
        fits, sds = np.array(self._fits), np.array(self._sds)
        median = np.median(fits, axis=0)
        spread = 1.4826 * np.median(np.abs(fits - median), axis=0)
        true_var = np.maximum(spread**2 - np.median(sds, axis=0) ** 2, 0.0)
        se_median = 1.25 * np.maximum(spread, np.median(sds, axis=0)) / math.sqrt(n)
        sd = np.sqrt(true_var + se_median**2 + self.floor_sd**2)
        return WidthPrior(median, np.minimum(sd, self.calibration_sd))
