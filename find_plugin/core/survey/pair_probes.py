"""Where a survey's ring measures once it shows two emitters, and how a located pair is checked.

- :func:`member_design`: the designed probes that locate a fitted pair's members best;
- :func:`check_points` and :func:`members_check`: the points at and beyond each member where a
  located pair's model must predict counts it was not fitted to, and that test;
- :func:`clear_of_third`: the probes where no listed third emitter adds light the two-emitter
  model would take as its members'.

Normalised units of the calibration (offsets over the calibrated sigmas), counts per dwell; the
fits are :mod:`.pair_fit`'s. Pure numpy; no hardware.
"""

from __future__ import annotations

import math

import numpy as np

from .emitter_model import CENTRE_BOUND, expected_counts
from .pair_fit import ShapeFit

#: A probe is left out where a listed third emitter lies less far from it than this, in
#: squared lateral sigmas beyond the nearer member's: there a third emitter adds
#: exp(-12.4 / 2) = 0.2 % of a member's light per its brightness ratio (2 % from one 10 times
#: brighter), which the two-emitter model takes as its members'. (A 194 kcps neighbour 3.9
#: sigma beyond one member of an equal pair 1.2 sigma apart pushed that member 0.2-0.5 sigma
#: outward in 4 of 12 simulated shape tests, with a stated sd of 0.04: a false claim in bench
#: survey's pairs part, seed 7707.)
THIRD_CHI2 = 12.4
#: A listed position within this many lateral sigmas of a fitted member is that member.
LISTED_IS_MEMBER = 1.0


def member_design(fit: ShapeFit, candidates, points: int) -> np.ndarray:
    """Choose ``points`` probes among ``candidates`` (c, 3) normalised offsets (repeats
    allowed) that locate the pair's members best: one at a time, each the probe after whose
    dwell the worse-located member's position variance (the trace of its 3D covariance in the
    fitted widths) is smallest, by the fitted pair's information with flicker-aware variances.
    Returns (points, 3) offsets."""
    cand = np.asarray(candidates, dtype=float).reshape(-1, 3)
    if cand.shape[0] == 0 or fit.pair_parameters is None or fit.pair_information is None:
        raise ValueError("member_design needs candidates and a fit with a pair")
    theta = fit.pair_parameters
    lam, jac = expected_counts(theta, cand, fit.background, 2)
    var = np.maximum(lam + fit.flicker_sq * (lam - fit.background) ** 2, 1e-12)
    cov = np.linalg.pinv(fit.pair_information)
    scale = np.zeros((2, theta.size))
    w = np.exp(theta[-3:])
    for k, iu in enumerate((2, 5)):
        scale[k, iu:iu + 3] = 1.0 / w
    chosen = []
    for _ in range(int(points)):
        cj = jac @ cov  # (c, p)
        denom = var + np.einsum("cp,cp->c", cj, jac)
        traces = np.array([np.sum(np.diag(cov) * s**2) for s in scale])
        after = traces[None, :] - ((cj**2) @ (scale**2).T) / denom[:, None]
        best = int(np.argmin(after.max(axis=1)))
        chosen.append(cand[best])
        cov = cov - np.outer(cj[best], cj[best]) / denom[best]
    return np.array(chosen)


#: The members' check (:func:`members_check`) fails a true pair with this probability.
CHECK_FALSE_ALARM = 1e-3
_CHECK_Z = 3.0902  # the standard normal's 1 - CHECK_FALSE_ALARM quantile
#: The prediction's own variance (from the fit's information) is taken this many times over:
#: a dim member's position error is longer-tailed than the information says (the amplitude
#: trades against the distance), and a small error in it changes the counts predicted a
#: member's sigma beyond it much. At 1, 4 of 29 simulated true pairs 1.2-2 sigma apart failed
#: the check with the axial sigma 6 % off (designed: 1e-3).
PREDICTION_INFLATION = 4.0


def check_points(fit: ShapeFit) -> np.ndarray:
    """The normalised offsets (8, 3) from the focus where a resolved pair's model is checked:
    each member, 1 sigma beyond it on the pair's axis (away from the other member) and 1 sigma
    to either side of the axis, each in its member's fitted depth. A third emitter, or a single
    emitter the two-emitter fit split, shows there as counts the model does not predict."""
    if fit.pair_parameters is None:
        raise ValueError("check_points needs a fit with a pair")
    members = np.column_stack([fit.pair_centres, fit.pair_depths])
    axis = members[1, :2] - members[0, :2]
    norm = float(np.hypot(*axis))
    axis = axis / norm if norm > 1e-9 else np.array([1.0, 0.0])
    across = np.array([-axis[1], axis[0]])
    points = []
    for member, outward in ((members[0], -axis), (members[1], axis)):
        for step in (np.zeros(2), outward, across, -across):
            points.append(member + np.append(step, 0.0))
    return np.array(points)


def members_check(fit: ShapeFit, offsets, counts) -> tuple[float, float]:
    """Check a resolved pair's model on counts it was not fitted to: return the chi-square of
    ``counts`` (m,) at normalised ``offsets`` (m, 3) around the pair model's prediction, with
    the fit's flicker-aware variances (var = lambda + f^2 (lambda - b)^2) plus the
    prediction's own variance (from the fit's information, :data:`PREDICTION_INFLATION` times),
    and the chi-square
    (m degrees of freedom) that a true pair exceeds with probability
    :data:`CHECK_FALSE_ALARM` (Wilson-Hilferty). Non-finite counts are left out."""
    if fit.pair_parameters is None:
        raise ValueError("members_check needs a fit with a pair")
    xyz = np.asarray(offsets, dtype=float).reshape(-1, 3)
    n = np.asarray(counts, dtype=float).reshape(-1)
    if xyz.shape[0] != n.size:
        raise ValueError(f"{xyz.shape[0]} offsets but {n.size} counts")
    ok = np.isfinite(n)
    lam, jac = expected_counts(fit.pair_parameters, xyz[ok], fit.background, 2)
    var = np.maximum(lam + fit.flicker_sq * (lam - fit.background) ** 2, 1.0)
    if fit.pair_information is not None:  # the prediction's own error, from the fit's
        var = var + PREDICTION_INFLATION * np.einsum("mp,pq,mq->m", jac,
                                                     np.linalg.pinv(fit.pair_information), jac)
    chi2 = float(np.sum((n[ok] - lam) ** 2 / var))
    k = max(int(ok.sum()), 1)
    limit = k * (1.0 - 2.0 / (9.0 * k) + _CHECK_Z * math.sqrt(2.0 / (9.0 * k))) ** 3
    return chi2, float(limit)


def clear_of_third(offsets, members_xy, listed_xy) -> np.ndarray:
    """Return the normalised probe ``offsets`` (m, 3) where no listed third emitter adds light
    the pair model would take as its members' (:data:`THIRD_CHI2`).

    ``members_xy`` (2, 2): the fitted members' lateral offsets; ``listed_xy`` (k, 2): the other
    listed emitters' lateral offsets from the focus (lateral: a listed depth is a scan's plane,
    not the emitter's, and leaving a depth apart out only overstates a neighbour's light). A
    listed position is a third emitter only when it is no member (:data:`LISTED_IS_MEMBER`) and
    beyond the members' reach (:data:`~.emitter_model.CENTRE_BOUND` per axis): a pair's listed
    partner the fit has not placed yet is none (taken for one, it cost 4 of 28 pairs 1.5-2
    sigma apart in bench survey's pairs part, seed 7788)."""
    offsets = np.asarray(offsets, dtype=float).reshape(-1, 3)
    members = np.asarray(members_xy, dtype=float).reshape(2, 2)
    listed = np.asarray(listed_xy, dtype=float).reshape(-1, 2)
    if len(listed) == 0 or len(offsets) == 0:
        return offsets
    to_member = np.linalg.norm(listed[:, None, :] - members[None], axis=2).min(axis=1)
    beyond_reach = np.max(np.abs(listed), axis=1) > CENTRE_BOUND
    third = listed[(to_member > LISTED_IS_MEMBER) & beyond_reach]
    if len(third) == 0:
        return offsets
    lateral = offsets[:, None, :2]
    near_member = np.min(np.sum((lateral - members[None]) ** 2, axis=2), axis=1)
    near_third = np.min(np.sum((lateral - third[None]) ** 2, axis=2), axis=1)
    return offsets[near_third - near_member >= THIRD_CHI2]
