"""One emitter or two? The lateral ring test a survey runs after a confirmed focus.

A confocal focus climbs the combined peak of everything under the PSF. Two emitters closer than
about two lateral sigmas make one peak (the sum of two Gaussians is unimodal up to a separation
of 2 sigma), so the final check, which tests only that the stage is at *a* maximum, confirms the
blend. What gives a blend away is its shape: it is elongated along the pair's axis. A round
emitter's ring response (the rate at ``RING_POINTS`` points on a circle of normalised radius
``RING_RADIUS`` around the focus, with the centre) is the same in every direction once the
lateral widths are right; a blend's is not.

The test fits two models to the ring's counts by Poisson maximum likelihood (all in normalised
units of the calibration: offsets over the calibrated sigmas, counts per dwell):

- one emitter: amplitude, lateral centre, lateral widths ``w`` (x, y; 1 = the calibration);
- two emitters of the same widths: two amplitudes and two lateral centres.

Each emitter also has a depth offset from the focal plane (prior: the focus's z error and a
pair's spread; unfitted by in-plane probes, fitted by the designed ones one axial sigma above
and below, :func:`~.pair_probes.member_design`). The widths have a prior: the survey learns
them from the emitters it has judged single (:class:`WidthPopulation`; the calibration's own
widths, known to +-10 %, before that), so a calibration error, which elongates every emitter
alike along x or y, is not taken for a pair, while a pair, which elongates one emitter along
its own axis, is. The
drop in chi-square from one emitter to two, the priors included (a single emitter widened beyond
the population's widths pays for it), with variances that allow for the emitter's flicker (which
grows with its brightness, and is estimated from the same counts: the drop is mapped from its F
tail to the chi-square scale) decides (:data:`PAIR_THRESHOLD`). When it calls a
pair, the two fitted centres and their Fisher covariance say whether each member can be located
inside its target zone (a *resolved* pair) or not; :mod:`.triple_fit` asks whether a third
emitter hides under the two.

Pure numpy/scipy; no hardware.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..zone import TargetZone
from .emitter_model import (
    BOUND_MARGIN,
    CENTRE_BOUND,
    DEPTH_BOUND,
    MIN_LOG_AMPLITUDE,
    Priors,
    expected_counts,
    minimise,
)
from .widths import WidthPrior

#: Points on the ring (evenly spaced directions).
RING_POINTS = 8
#: The ring's normalised radius (in calibrated sigmas). Farther out a lateral elongation
#: changes the rate more (by r^2 dw / w, relatively) and a dim member beside a bright one is a
#: larger share of the rate, so a ring at 2 sigma named more pairs in a Gaussian field (bench
#: survey's pairs part, seeds 5531 / 7707: 47 / 49 named against 45 / 45 at 1.25); but there
#: the PSF's own tail is least Gaussian: under a strongly aberrated PSF (air 0.95, cover glass
#: +40 µm, simulated) the 2 sigma ring made a phantom pair (1 false claim in each of 2 fields
#: of ~75 isolated emitters) and more unresolved singles, the 1.25 one none.
RING_RADIUS = 1.25
#: The evidence above which the ring calls a pair: the drop in chi-square (the priors'
#: included) from one emitter to two, on the scale of a chi-square of PAIR_DOF degrees of
#: freedom (whose 99.5 % quantile is 14.9); on simulated single emitters, flickering or not,
#: 0 of 450 exceed it (tests/test_pair_fit.py checks subsets).
PAIR_THRESHOLD = 15.0
#: The prior sd of an emitter's depth offset from the focal plane the ring is measured in
#: (normalised), unless the caller states it.
DEPTH_SD = 0.2
#: The evidence's degrees of freedom under one emitter: what the second emitter adds (its
#: amplitude and lateral centre, and the split of the first's centre).
PAIR_DOF = 4
#: Below this likelihood ratio after the minimum rounds, the peak is called single at once
#: (when its counts are quiet). A dim member 1-1.9 sigma beside a bright one shows only
#: slowly: at 4, 4 quiet pairs of bench survey's pair fields were called single after two
#: rounds with evidence 2.6-3.9; at 2, in 200 simulated quiet pairs 1-1.9 sigma apart, 3-8 : 1,
#: 189 were located against 183, none more wrong, for 13 more ring dwells per quiet single
#: (38.5 against 25.7: a chi-square of 4 degrees of freedom exceeds 2 with P 0.74).
SINGLE_THRESHOLD = 2.0



def ring_offsets(radius: float = RING_RADIUS, points: int = RING_POINTS) -> np.ndarray:
    """Return the (points + 1, 2) normalised lateral offsets of one round: the centre, then the
    ring counter-clockwise from +x."""
    if not (math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be > 0 (normalised), got {radius!r}")
    if int(points) != points or points < 5:
        raise ValueError(f"points must be an integer >= 5, got {points!r}")
    theta = 2.0 * math.pi * np.arange(int(points)) / int(points)
    ring = float(radius) * np.column_stack([np.cos(theta), np.sin(theta)])
    return np.vstack([np.zeros((1, 2)), ring])


@dataclass(frozen=True)
class ShapeFit:
    """The ring test's two fits (normalised lateral units, counts per dwell).

    ``ratio``: the evidence for two emitters, the drop in chi-square from one to two emitters
    with flicker-aware variances, over the two-emitter fit's chi-square per degree of freedom;
    ``single_centre`` (2,), ``single_amplitude``, ``log_width`` (2,) and ``log_width_sd`` (2,):
    the one-emitter fit;
    ``pair_centres`` (2, 2) (lateral), ``pair_amplitudes`` (2,) (the brighter first) and
    ``pair_covariance`` (2, 3, 3) of each centre (x, y in calibrated sigmas, then depth): the
    two-emitter fit, located by quasi-likelihood (counts weighted by Poisson over their
    flicker-aware variance).
    """

    ratio: float
    single_centre: np.ndarray
    single_amplitude: float
    log_width: np.ndarray
    log_width_sd: np.ndarray
    pair_centres: np.ndarray
    pair_amplitudes: np.ndarray
    pair_covariance: np.ndarray
    pair_log_width: np.ndarray = field(default_factory=lambda: np.zeros(2))
    #: the two-emitter fit's log axial width (over the calibration's)
    pair_log_axial: float = 0.0
    #: the counts' spread over Poisson's (Pearson chi-square per degree of freedom of the
    #: two-emitter fit, at least 1)
    dispersion: float = 1.0
    #: the members' depth offsets from the focal plane (2,) (normalised)
    pair_depths: np.ndarray = field(default_factory=lambda: np.zeros(2))
    #: the relative flicker variance f^2 of the counts (var = lambda + f^2 (lambda - b)^2)
    flicker_sq: float = 0.0
    #: the expected background counts per dwell the fit used
    background: float = 0.0
    #: the pair's fitted parameters and their information (what
    #: :func:`~.pair_probes.member_design` needs)
    pair_parameters: np.ndarray | None = None
    pair_information: np.ndarray | None = None
    #: how much worse the best rival configuration of the two-emitter fit is (twice the
    #: negative log likelihood's difference over the dispersion: a chi-square; inf when every
    #: start ended in the same configuration). Low: the counts do not tell the two apart, and
    #: the members' covariance, which describes one optimum, says nothing of the other.
    rival_chi2: float = math.inf
    #: what :meth:`profile_chi2` refits (the probes, counts, background, priors, weights, the
    #: located fit's negative log likelihood and spread)
    _profile_data: tuple | None = field(default=None, repr=False, compare=False)
    #: what :func:`~.triple_fit.third_emitter_evidence` found (asked again: not refitted)
    _third: list = field(default_factory=list, repr=False, compare=False)

    def profile_chi2(self, member: int | None = None, step: float | None = None) -> float:
        """Return the least chi-square (the quasi-likelihood's, over the spread) at which
        ``member`` (0: the brighter, 1; None: either) can lie ``step`` (normalised, in the
        fitted widths; None: the target zone's radius at eps = 0.1) from its fitted position
        along the pair's axis, the rest refitted (inf without the fit's data):
        the members' position error where the Fisher covariance is too hopeful (a dim member's
        amplitude trades against its distance, a curved valley). Two refits per member:
        asked for only when the rest says "located"."""
        if self._profile_data is None or self.pair_parameters is None:
            return math.inf
        xyz, n, background, priors, weights, nll, spread = self._profile_data
        # the weights follow the fit's probe order; the parameters are brighter first, which
        # changes nothing of the likelihood
        members = (0, 1) if member is None else (int(member),)
        return _profile_chi2(self.pair_parameters, nll, (xyz, n, background, priors, weights),
                             spread, members,
                             TargetZone().radius if step is None else float(step))

    def member_within_reach(self, k: int) -> bool:
        """Return whether member ``k`` (0: the brighter) lies clear of the fit's bounds (see
        :attr:`members_within_reach`) and within a close pair's depths: a member fitted deeper
        than :data:`~.emitter_model.DEPTH_BOUND` (beyond a close pair's reach, where
        :func:`~.emitter_model.depth_bound` lets it) is a chance neighbour whose depth the
        close pair's prior pulls towards the plane (a neighbour 1.7 axial sigmas deep fitted at
        1.1 with P(in zone) 1.000 was a false claim): its light is modelled, it is not
        located."""
        lateral = np.abs(self.pair_centres[k]) < CENTRE_BOUND - BOUND_MARGIN
        depth = abs(float(self.pair_depths[k])) < DEPTH_BOUND - BOUND_MARGIN
        return bool(np.all(lateral) and depth)

    def member_within_lateral_reach(self, k: int) -> bool:
        """Return whether member ``k`` lies clear of the fit's lateral bound
        (:data:`~.emitter_model.CENTRE_BOUND`), at whatever depth: not the tail of something
        farther off held at the bound, whose misfit grows with the counts."""
        return bool(np.all(np.abs(self.pair_centres[k]) < CENTRE_BOUND - BOUND_MARGIN))

    @property
    def members_within_reach(self) -> bool:
        """Get whether both fitted members lie clear of the fit's bounds (a member at
        :data:`~.emitter_model.CENTRE_BOUND` or :func:`~.emitter_model.depth_bound` is held
        there, its position no estimate: the tail of something farther off; one deeper than
        a close pair's members is not located either)."""
        return self.member_within_reach(0) and self.member_within_reach(1)

    @property
    def separation(self) -> float:
        """Get the pair's lateral separation in PSF sigmas (the fitted widths)."""
        d = (self.pair_centres[0] - self.pair_centres[1]) / np.exp(self.pair_log_width)
        return float(np.hypot(*d))


def fit_shape(offsets, counts, background: float, prior: WidthPrior | None = None,
              depth_sd: float = DEPTH_SD) -> ShapeFit:
    """Fit one and two emitters to ring counts.

    ``offsets`` (m, 2) or (m, 3): the probes' normalised offsets from the focus (lateral over
    the calibrated lateral sigmas; depth, when given, over the axial one; 0 without); ``counts``
    (m,): the counts of one dwell at each; ``background``: the expected background counts per
    dwell; ``depth_sd``: the prior sd of each emitter's depth offset from the focal plane
    (normalised).
    """
    xyz, n = _checked_probes(offsets, counts, background, depth_sd)
    priors = Priors(prior if prior is not None else WidthPrior(np.zeros(2), np.full(2, 0.1)),
                     float(depth_sd))
    theta1, info1 = _fit_single(xyz, n, background, priors)
    theta2, rival_gap = _fit_pair(theta1, xyz, n, background, priors)
    ratio, lam2, var, f2, spread, dof = _nested_drop(xyz, n, background, priors, (theta1, 1),
                                                     (theta2, 2))
    poisson = max(float(np.sum((n - lam2) ** 2 / np.maximum(lam2, 1e-12))) / dof, 1.0)
    # the members' positions: the quasi-likelihood refit (each count weighted by lambda over
    # its variance), its covariance the inverse information times the spread left
    located, nll_q, info_q = minimise(theta2, xyz, n, background, 2, priors, lam2 / var)
    located, cov_q = _brighter_first(located, np.linalg.pinv(info_q) * spread)
    cov1 = np.linalg.pinv(info1)
    return ShapeFit(
        ratio=ratio,
        dispersion=poisson,
        single_centre=theta1[1:3].copy(), single_amplitude=math.exp(theta1[0]),
        log_width=theta1[-3:-1].copy(),
        log_width_sd=np.sqrt(np.maximum(np.diag(cov1)[-3:-1] * poisson, 1e-12)),
        pair_centres=np.array([located[2:4], located[5:7]]),
        pair_amplitudes=np.exp(np.clip(located[:2], MIN_LOG_AMPLITUDE, 30.0)),
        pair_covariance=np.array([cov_q[2:5, 2:5], cov_q[5:8, 5:8]]),
        pair_log_width=located[-3:-1].copy(), pair_log_axial=float(located[-1]),
        pair_depths=located[[4, 7]].copy(),
        flicker_sq=f2, background=float(background), pair_parameters=located,
        pair_information=info_q / spread,
        rival_chi2=2.0 * rival_gap / poisson if math.isfinite(rival_gap) else math.inf,
        _profile_data=(xyz, n, float(background), priors, lam2 / var, nll_q, spread))


def _nested_drop(xyz, n, background: float, priors: Priors, small: tuple, large: tuple):
    """The evidence for ``large`` over ``small`` ((parameters, emitters) each) on the counts
    ``n``, and the larger fit's counts, variances, f^2, spread and degrees of freedom. Flicker
    (var = lambda + f^2 (lambda - b)^2, f^2 from the larger fit) and the larger fit's spread
    (>= 1) scale the drop; each chi-square has its priors' (a widened single emitter pays, as a
    blend does). In one focal plane the depths and the axial width are the priors' alone."""
    (theta_s, k_s), (theta_l, k_l) = small, large
    lam_s, _ = expected_counts(theta_s, xyz, background, k_s)
    lam_l, _ = expected_counts(theta_l, xyz, background, k_l)
    dof = max(n.size - theta_l.size + (k_l + 1 if np.all(xyz[:, 2] == 0) else 0), 1)
    f2 = _flicker_sq(n, lam_l, background)
    var = np.maximum(lam_l + f2 * (lam_l - background) ** 2, 1e-12)
    chi_s = float(np.sum((n - lam_s) ** 2 / var)) + 2.0 * priors.penalty(theta_s, k_s)[0]
    chi_l = float(np.sum((n - lam_l) ** 2 / var)) + 2.0 * priors.penalty(theta_l, k_l)[0]
    spread = max(chi_l / dof, 1.0)
    drop = max(chi_s - chi_l, 0.0) / spread
    return _evidence(drop, dof, f2 * (lam_l - background) ** 2 / var), lam_l, var, f2, spread, dof


def _evidence(drop: float, dof: int, flicker_share: np.ndarray) -> float:
    """The chi-square drop on the scale of a known variance (chi-square, ``PAIR_DOF`` degrees of
    freedom): the flicker's part of the variance (``flicker_share`` per count) is estimated
    from the same counts, so the drop over it is F-distributed, with the variance's degrees of
    freedom ``dof`` over the flicker's squared share (Satterthwaite); mapped to the chi-square
    of the same tail probability."""
    share = float(np.mean(flicker_share)) if np.size(flicker_share) else 0.0
    if drop <= 0 or share <= 1e-6:
        return drop
    from scipy import stats  # here, not at import: a command's --help never loads scipy

    tail = stats.f.logsf(drop / PAIR_DOF, PAIR_DOF, max(dof, 1) / share**2)
    return float(stats.chi2.isf(math.exp(tail), PAIR_DOF)) if tail > -700 else drop


def _checked_probes(offsets, counts, background: float, depth_sd: float):
    """The probes as (m, 3) normalised offsets and their counts (m,); bad input raises."""
    xy = np.asarray(offsets, dtype=float)
    xy = xy.reshape(-1, xy.shape[-1]) if xy.ndim else xy.reshape(-1, 2)
    n = np.asarray(counts, dtype=float).reshape(-1)
    if xy.shape[-1] not in (2, 3) or n.size != xy.shape[0] or n.size < 9:
        raise ValueError(f"need >= 9 counts matching the offsets ((m, 2) or (m, 3)), got "
                         f"{n.size} for {xy.shape} offsets")
    if not (math.isfinite(background) and background >= 0):
        raise ValueError(f"background must be >= 0 counts, got {background!r}")
    if not (math.isfinite(depth_sd) and depth_sd > 0):
        raise ValueError(f"depth_sd must be > 0 (normalised), got {depth_sd!r}")
    if xy.shape[-1] == 2:
        xy = np.column_stack([xy, np.zeros(xy.shape[0])])
    return xy, n


def _fit_single(xyz, n, background, priors: Priors):
    """The one-emitter fit: its parameters and Fisher information."""
    centre = np.all(np.abs(xyz) < 1e-9, axis=1)
    peak = max(float(np.mean(n[centre])) if centre.any() else float(n.max()),
               background + 1.0) - background
    theta = np.concatenate([[math.log(max(peak, 1e-3))], np.zeros(3),
                            priors.widths.log_width, [0.0]])
    theta, _, info = minimise(theta, xyz, n, background, 1, priors)
    return theta, info


#: The two-emitter fit's starts: (the brighter member's share of the amplitude, the starting
#: separation in calibrated sigmas), each along the one-emitter fit's residual elongation and
#: +-45 degrees from it, an unequal pair's dimmer member on either side (the elongation has
#: no sign). A bright member with a dim one far out and two near-equal members
#: close together make similar blends (the amplitudes trade against the separation): each kind
#: gets its own start, so a fit does not stop in the wrong one.
PAIR_STARTS = ((0.6, 1.0), (0.85, 1.6))
#: Iterations of each start before the best ones are fitted to convergence, and how many.
START_ITERATIONS, REFINED_STARTS = 8, 3
#: Two optima of the two-emitter fit are different configurations when a member of one lies
#: farther than this (normalised) from the nearer member of the other: a target zone's
#: diameter (radius 0.46 at eps = 0.1).
RIVAL_DISTANCE = 0.9


def _fit_pair(theta1, xyz, n, background, priors: Priors) -> tuple[np.ndarray, float]:
    """The two-emitter fit (Poisson) from :data:`PAIR_STARTS`; returns the best optimum and
    the negative log posterior by which the best *rival* optimum (a different configuration,
    :data:`RIVAL_DISTANCE`) is worse (inf: none found)."""
    lam1, _ = expected_counts(theta1, xyz, background, 1)
    rel = xyz[:, :2] - theta1[1:3]
    angle = np.arctan2(rel[:, 1], rel[:, 0])
    resid = (n - lam1) * (np.hypot(rel[:, 0], rel[:, 1]) > 0.5)
    axis = 0.5 * math.atan2(float(resid @ np.sin(2 * angle)), float(resid @ np.cos(2 * angle)))
    a1 = math.exp(theta1[0])
    optima = []
    for frac, sep in PAIR_STARTS:
        # an equal split is its own mirror image; an unequal one is started on both sides
        turns = [0.0, 45.0, -45.0] + ([180.0, 225.0, 135.0] if frac > 0.7 else [])
        for phi in axis + np.deg2rad(turns):
            d = sep * np.array([math.cos(phi), math.sin(phi), 0.0])
            th = np.concatenate([[math.log(a1 * frac + 1e-3), math.log(a1 * (1 - frac) + 1e-3)],
                                 theta1[1:4] + d * (1 - frac), theta1[1:4] - d * frac,
                                 theta1[-3:]])
            x, f, _ = minimise(th, xyz, n, background, 2, priors, iterations=START_ITERATIONS)
            optima.append((f, x))
    # the starts run a few iterations each; the best, and the best of the different
    # configurations, are then fitted to convergence
    optima.sort(key=lambda o: o[0])
    refined = sorted((minimise(x, xyz, n, background, 2, priors)[:2]
                      for _, x in optima[:REFINED_STARTS]), key=lambda o: o[1])
    best, best_f = refined[0]
    rival = next((f for x, f in refined[1:] if _different(best, x)), None)
    if rival is None:  # the best different quick start, refined
        other = next((x for _, x in optima[REFINED_STARTS:] if _different(best, x)), None)
        if other is not None:
            x, f = minimise(other, xyz, n, background, 2, priors)[:2]
            rival = f if _different(best, x) else None
    return best, (max(rival - best_f, 0.0) if rival is not None else math.inf)


def _profile_chi2(theta: np.ndarray, nll: float, data: tuple, spread: float,
                  members, step: float) -> float:
    """The least chi-square rise (twice the weighted negative log likelihood's, over
    ``spread``) when one of ``members`` of the fitted pair ``theta`` (brighter first) is held
    ``step`` fitted widths from its position, inward or outward along the pair's
    axis, and everything else is refitted. ``data``: (probes, counts, background, priors,
    weights) of the fit."""
    xyz, n, background, priors, weights = data
    w = np.exp(theta[-3:-1])
    axis = (theta[5:7] - theta[2:4]) / w
    norm = float(np.hypot(*axis))
    axis = axis / norm if norm > 1e-9 else np.array([1.0, 0.0])
    least = math.inf
    for iu in (2 + 3 * int(k) for k in members):
        free = np.ones(theta.size, dtype=bool)
        free[iu:iu + 2] = False
        for sign in (1.0, -1.0):
            held = theta.copy()
            held[iu:iu + 2] = theta[iu:iu + 2] + sign * step * axis * w
            _, f, _ = minimise(held, xyz, n, background, 2, priors, weights, free=free)
            least = min(least, 2.0 * (f - nll) / spread)
    return max(least, 0.0)


def _members(theta: np.ndarray) -> np.ndarray:
    """A pair's two members' normalised positions (2, 3) from its parameters."""
    return np.array([theta[2:5], theta[5:8]])


def _different(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two pair optima are different configurations (:data:`RIVAL_DISTANCE`): a member
    of one far from both members of the other."""
    ma, mb = _members(a), _members(b)
    d = np.linalg.norm(ma[:, None, :] - mb[None, :, :], axis=2)
    return bool(max(d.min(axis=1).max(), d.min(axis=0).max()) > RIVAL_DISTANCE)


def _flicker_sq(n, lam, background, inflation: float = 1.0) -> float:
    """The relative flicker variance f^2 by moments: the counts' spread beyond Poisson over the
    squared emitter counts (>= 0); ``inflation``: the squared residuals' correction for the
    parameters fitted (counts over degrees of freedom)."""
    bright = np.maximum(lam - background, 0.0)
    excess = float(np.sum(inflation * (n - lam) ** 2 - lam))
    return max(excess / max(float(np.sum(bright**2)), 1e-12), 0.0)


def _brighter_first(theta: np.ndarray, cov: np.ndarray):
    """The pair's parameters and covariance with the brighter member first."""
    if theta[1] <= theta[0]:
        return theta, cov
    order = np.array([1, 0, 5, 6, 7, 2, 3, 4, 8, 9, 10])
    return theta[order], cov[np.ix_(order, order)]
