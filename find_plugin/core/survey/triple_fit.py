"""A third emitter under two? The test a located pair, or an emitter located beside a
neighbour, passes last before the survey claims it.

A close pair beside a third emitter fits as two emitters with one member at the close pair's
blend, which lies in neither member's target zone, and the two-emitter fit states that member's
position as surely as a real one's (P(in zone) 1 in simulated triples). Three emitters, started
from each member split in two, are fitted to the same counts and priors as the two
(:mod:`.pair_fit`, normalised units, counts per dwell); the evidence is the drop in chi-square
from two emitters to three, on the scale of the pair test's (:data:`~.pair_fit.PAIR_THRESHOLD`).

Pure numpy/scipy; no hardware.
"""

from __future__ import annotations

import math

import numpy as np

# the ring fit's own machinery, shared within this package
from .emitter_model import Priors, minimise
from .pair_fit import (
    REFINED_STARTS,
    START_ITERATIONS,
    ShapeFit,
    _members,
    _nested_drop,
)


def third_emitter_evidence(fit: ShapeFit) -> float:
    """Return the evidence for a third emitter under the two of ``fit`` (0 without the fit's
    data): the drop in chi-square from two emitters to three, on the scale of
    :data:`~.pair_fit.PAIR_THRESHOLD` as :attr:`~.pair_fit.ShapeFit.ratio` is from one to two.
    Several refits: asked for last, and kept on the fit (asked again, not refitted)."""
    if fit._profile_data is None or fit.pair_parameters is None:
        return 0.0
    if not fit._third:
        xyz, n, background, priors = fit._profile_data[:4]
        fit._third.append(_third_evidence(fit.pair_parameters, xyz, n, background, priors))
    return fit._third[0]


def third_emitter_tested(fit: ShapeFit) -> bool:
    """Return whether :func:`third_emitter_evidence` has been asked of ``fit`` (it is asked
    last, once everything else locates the members)."""
    return bool(fit._third)


#: The three-emitter fit's starts: each member of the pair split in two, this far apart
#: (normalised), along each of ``TRIPLE_ANGLES`` (degrees; the split has no sign).
TRIPLE_SPLIT, TRIPLE_ANGLES = 0.8, (0.0, 45.0, 90.0, 135.0)


def _third_evidence(theta2: np.ndarray, xyz: np.ndarray, n: np.ndarray, background: float,
                    priors: Priors) -> float:
    """The evidence for three emitters over the pair ``theta2`` (brighter first): the
    three-emitter fit started from each member split in two (:data:`TRIPLE_SPLIT`,
    :data:`TRIPLE_ANGLES`), the drop in chi-square with flicker-aware variances from the
    three-emitter fit, over its spread (:func:`~.pair_fit._nested_drop`, as the pair's)."""
    log_a, members, widths = theta2[:2], _members(theta2), theta2[-3:]
    optima = []
    for k in (0, 1):
        for phi in np.deg2rad(TRIPLE_ANGLES):
            d = 0.5 * TRIPLE_SPLIT * np.array([math.cos(phi), math.sin(phi), 0.0])
            half = log_a[k] - math.log(2.0)
            other = 1 - k
            th = np.concatenate([[half, half, log_a[other]], members[k] + d, members[k] - d,
                                 members[other], widths])
            optima.append(minimise(th, xyz, n, background, 3, priors,
                                    iterations=START_ITERATIONS)[:2])
    optima.sort(key=lambda o: o[1])
    theta3 = min((minimise(x, xyz, n, background, 3, priors)[:2]
                  for x, _ in optima[:REFINED_STARTS]), key=lambda o: o[1])[0]
    theta2 = minimise(theta2, xyz, n, background, 2, priors)[0]
    return _nested_drop(xyz, n, background, priors, (theta2, 2), (theta3, 3))[0]
