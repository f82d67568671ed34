"""The shape test's verdict on a focused peak (:mod:`.survey_pair` measures it): one emitter, a
resolved pair, one emitter beside a neighbour, or a blend, and its words for people.

Positions in µm, rates in counts/s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.survey.pair_fit import ShapeFit


@dataclass(frozen=True)
class ShapeVerdict:
    """What the shape test found.

    ``kind``: "single", "pair" (resolved: ``members_um`` (2, 3) µm, the brighter first, their
    ``amplitudes_cps`` (2,) and ``p_in_zone`` (2,)), "beside" (one emitter located, member
    ``near_member``, and a neighbour far enough off to be a peak of its own, whose tail the fit
    took into account) or "blend" (two emitters that cannot be located apart); ``fit``: the
    last fit; ``measurements``: dwells spent.
    """

    kind: str
    fit: ShapeFit | None
    measurements: int
    rounds: int
    members_um: np.ndarray | None = None
    amplitudes_cps: np.ndarray | None = None
    p_in_zone: np.ndarray | None = None
    #: the members' check that refused a located pair: (chi-square, its limit), (inf, 0) when
    #: too few check points could be measured; None if none
    check_failed: tuple[float, float] | None = None
    #: "beside": which of ``members_um`` is the focused emitter (the other is a neighbour)
    near_member: int = 0
    #: where the shape was measured (µm): the confirmed focus the ring was centred on
    focus_um: np.ndarray | None = None
    #: "blend": the evidence for a third emitter that refused members located otherwise
    #: (NaN: refused for something else)
    third_evidence: float = math.nan

    def describe(self) -> str:
        """Return the verdict for people (one line, no commas)."""
        if self.fit is None:
            return "shape not tested"
        f = self.fit
        head = (f"two emitters {f.separation:.2g} sigma apart (likelihood ratio "
                f"{f.ratio:.3g} in {self.rounds} ring rounds)")
        if self.kind == "pair":
            return head + "; both located"
        if self.kind == "beside":
            return (f"one emitter located and light {f.separation:.2g} sigma beside it fitted as "
                    f"a second emitter (a neighbour or the PSF's own tail; likelihood ratio "
                    f"{f.ratio:.3g} in {self.rounds} ring rounds): the emitter's fitted lateral "
                    "position is recorded at the depth its axial probes centre")
        if self.kind == "blend" and math.isfinite(self.third_evidence):
            return head + (f"; the counts show a third emitter under the two (evidence "
                           f"{self.third_evidence:.3g}): the peak is recorded")
        if self.kind == "blend" and self.check_failed is not None and not self.check_failed[1]:
            return head + ("; too few of its members' check points lie inside the box and clear "
                           "of listed neighbours' light to check the pair's model: the peak is "
                           "recorded")
        if self.kind == "blend" and self.check_failed is not None:
            chi2, limit = self.check_failed
            return head + (f"; the pair's model missed the counts at its members (chi-square "
                           f"{chi2:.3g} over {limit:.3g}): the peak is recorded")
        if self.kind == "blend":
            return head + "; not separable: the blend's peak is recorded"
        return f"one emitter (likelihood ratio {f.ratio:.2g} in {self.rounds} ring rounds)"
