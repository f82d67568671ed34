"""When an emitter counts as gone: the loss rule every hardware loop shares.

Intensities are normalised (rate - background) / I_max; see :class:`LossWatch`.
"""

from __future__ import annotations

import numpy as np

from .outcome import Status

#: Normalised intensity under which only background is seen (the emitter is not there).
BACKGROUND_LEVEL = 0.1

#: Measurements of one of the paper's FiND-6 iterations (six samples and the centre): the unit
#: of ``lost_iterations``, so that the loss rule waits as long for every method.
PAPER_ITERATION_MEASUREMENTS = 7


class LossWatch:
    """Declares an emitter gone when the evidence of ``lost_iterations`` x 7 consecutive
    measurements (see :meth:`~.rig.FindLoop.evidence`) stays under ``threshold`` (normalised);
    the status then follows from the highest evidence seen (:func:`classify_loss`). Using every
    measurement keeps a blinking emitter (off for that long only rarely) from being taken for
    a bleached one."""

    def __init__(self, threshold: float, lost_iterations: int) -> None:
        self.threshold = float(threshold)
        self.limit = PAPER_ITERATION_MEASUREMENTS * int(lost_iterations)
        self.low_run, self.peak_seen, self.signal = 0, -np.inf, float("nan")

    def add(self, evidence: np.ndarray) -> bool:
        """Add one iteration's evidence; return whether the emitter now counts as gone."""
        for value in np.asarray(evidence, dtype=float):
            self.low_run = self.low_run + 1 if value < self.threshold else 0
        self.signal = float(np.nanmax(evidence))
        self.peak_seen = max(self.peak_seen, self.signal)
        return self.low_run >= self.limit

    def reset(self) -> None:
        """Start counting again (after a re-focus)."""
        self.low_run = 0

    def classify(self) -> tuple[Status, str]:
        """Return (status, reason) of the loss."""
        return classify_loss(self.peak_seen, self.signal, self.threshold)


def classify_loss(peak_seen: float, signal: float, threshold: float) -> tuple[Status, str]:
    """Return (status, reason) for an intensity that stayed under ``threshold``: ``peak_seen``
    the highest intensity seen in the run, ``signal`` the intensity now.

    From intensities alone a bleached emitter and one that left the focal volume at once look
    the same (background everywhere nearby): both are "bleached", the reason says so. "lost"
    keeps some signal (between background and the threshold); "not found" never had any.
    """
    if peak_seen >= 2.0 * threshold and signal < BACKGROUND_LEVEL:
        return Status.BLEACHED, (f"intensity fell from {peak_seen:.2f} to background "
                                 f"({signal:.2f}): bleached (or gone from the focal volume)")
    if peak_seen >= threshold:
        return Status.LOST, (f"emitter lost: intensity stayed under {threshold:g} "
                             f"(now {signal:.2f})")
    return Status.NOT_FOUND, f"intensity never reached {threshold:g} (best {peak_seen:.2f})"
