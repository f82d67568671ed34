"""The registry of focusing methods: each a name, a one-line description and a factory.

A factory takes what the instrument knows (:class:`Knowledge`: a noise estimate, whether the
emitter's peak is the calibrated I_max, a start-distance prior only if the caller has one) and
returns a :class:`Method` ready for a :class:`~find_plugin.core.focuser.Focuser`. The Monte-Carlo
benchmarks, the simulator and the hardware loops all select methods by name through
:func:`make_method`, so a method is one module (its stencil or rule) plus one line in
:data:`_REGISTRY`.

Normalised units throughout (positions per-axis PSF sigma, intensities over I_max); the
conversion from a :class:`~find_plugin.core.calibration.Calibration` lives in
:mod:`~find_plugin.core.parameters`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from . import _validate
from .focuser import Focuser
from .kalman import KalmanTracker
from .likelihood import MaximumLikelihoodStep, PlacedMaximumLikelihoodStep, RulePlacedStencil
from .rules import GradientStep, UpdateRule, lock_in_step
from .stencils import SixPointStencil, Stencil, TetrahedralStencil
from .theory import optimal_parameters, shot_noise_parameters


@dataclass(frozen=True)
class Knowledge:
    """What a method is told about the emitter and the noise when it is built.

    Give the noise as ``snr`` (the paper's additive Gaussian model: noise std 1/SNR in units of
    I_max) or as ``photons`` at the peak per measurement plus ``background`` photons per
    measurement (Poisson counts; the equivalent SNR is N / sqrt(N + B)).

    - ``amplitude_known``: the emitter's peak is exactly the calibrated I_max (an informed
      benchmark condition); False: it is fitted with a prior N(1, ``amplitude_sd``^2) (0.2: an
      I_max calibrated to about +-10 %; a survey of emitters of unknown brightness uses 1).
    - ``sigma_spread``: the PSF sigma is known to +-sigma_spread (relative; 0.1 from an
      auto-calibration or a datasheet); the in-zone decisions account for it.
    - ``start_distance``: the normalised distance the start is known to be from the emitter
      (sets the width of the position prior); None: not known, the generic prior "the emitter
      is within 2 sigma of the start" applies. ``start_distance_sd``: when given, the emitter
      is also known to lie on the shell |mu - start| = start_distance +- start_distance_sd (a
      start intensity measured beforehand). Only a caller that has such a prior gives one.
    - ``zone_probability``: the posterior probability of being in the target zone at which a
      model-based method declares "in zone" (0.97: right ~95-97 % of the time under a +-10 %
      calibration; a survey that must not move on too early asks for more).
    - ``eps``: intensity tolerance of the target zone.
    - ``careful``: a model-based method decides "in zone" only after a full cycle of samples,
      with several fits in a row sure of it and its posterior widened by the residuals (a
      refocus that must be right >= 99 % of the time; implied by an amplitude prior as wide as
      a survey's, :data:`UNKNOWN_AMPLITUDE_SD`).

    ``snr``, ``photons`` and ``background`` may be per-run (N,) arrays (a Monte-Carlo batch in
    which every run has its own calibration).
    """

    snr: float | np.ndarray | None = None
    photons: float | np.ndarray | None = None
    background: float | np.ndarray = 0.0
    amplitude_known: bool = False
    amplitude_sd: float = 0.2
    sigma_spread: float = 0.1
    start_distance: float | None = None
    start_distance_sd: float | None = None
    zone_probability: float = 0.97
    eps: float = 0.1
    careful: bool = False

    def __post_init__(self) -> None:
        if (self.snr is None) == (self.photons is None):
            raise ValueError("give exactly one of snr (Gaussian noise) or photons (Poisson)")
        if self.snr is not None:
            _validate.positive("snr", self.snr, allow_inf=True)
        else:
            _validate.positive("photons", self.photons)
        _validate.non_negative("background", self.background)
        _validate.positive("amplitude_sd", self.amplitude_sd)
        if not 0.0 <= self.sigma_spread < 1.0:
            raise ValueError(f"sigma_spread must be in [0, 1), got {self.sigma_spread!r}")
        if self.start_distance is not None:
            _validate.positive("start_distance", self.start_distance)
        if self.start_distance_sd is not None:
            if self.start_distance is None:
                raise ValueError("start_distance_sd needs a start_distance")
            _validate.positive("start_distance_sd", self.start_distance_sd)
        _validate.epsilon(self.eps)
        if not 0.5 <= self.zone_probability < 1.0:
            raise ValueError(f"zone_probability must be in [0.5, 1), got "
                             f"{self.zone_probability!r}")

    @property
    def snr_per_run(self) -> np.ndarray:
        """Get the SNR at the peak per measurement (N / sqrt(N + B) for Poisson counts), per
        run when the knowledge is per run."""
        if self.snr is not None:
            return np.asarray(self.snr, dtype=float)
        n, b = np.asarray(self.photons, dtype=float), np.asarray(self.background, dtype=float)
        return n / np.sqrt(n + b)

    @property
    def equivalent_snr(self) -> float:
        """Get the SNR at the peak per measurement (the lowest one of a per-run batch)."""
        return float(np.min(self.snr_per_run))

    def noise_kw(self) -> dict:
        """Return the noise model as keyword arguments of the likelihood steps."""
        if self.snr is not None:
            return {"snr": self.snr}
        return {"photons": self.photons, "background": self.background}


@dataclass
class Method:
    """A focusing method ready for a :class:`Focuser` (build a fresh one per Focuser: rules keep
    per-run memory).

    ``delta``: step size or sample radius (normalised); ``learning_rate``: the gradient methods'
    lambda (None for model-based ones); ``wants_centre``: the method's in-zone evidence is the
    intensity at the focus, so a hardware loop measures there after each iteration; ``tracks``:
    the method follows a moving emitter and starts from a focus (a tracking loop acquires one
    first).
    """

    name: str
    stencil: Stencil
    rule: UpdateRule
    delta: float
    learning_rate: float | None = None
    wants_centre: bool = True
    tracks: bool = False  # follows a moving emitter from a focus (start it focused)

    def focuser(self, start, **kwargs) -> Focuser:
        """Return a Focuser running this method from ``start`` (``kwargs`` go to Focuser)."""
        return Focuser(start, delta=self.delta, stencil=self.stencil, rule=self.rule, **kwargs)

    @property
    def estimate(self) -> np.ndarray | None:
        """Get the (N, 3) emitter-position estimate of a model-based method (None otherwise)."""
        return getattr(self.rule, "estimate", None)

    def posterior(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Return (estimate (N, 3), covariance (N, 3, 3)) of a model-based method after its
        first fit; None for a method without an estimate (or before the first fit)."""
        covariance = getattr(self.rule, "covariance", None)
        if self.estimate is None or covariance is None:
            return None
        return self.estimate, covariance()

    def fit_conflict(self) -> list[str] | None:
        """Return, per run, why a model-based method's fit no longer describes the counts (""
        while it does; see :meth:`~find_plugin.core.likelihood.MaximumLikelihoodStep.fit_conflict`),
        or None for a method without such a check."""
        check = getattr(self.rule, "fit_conflict", None)
        return None if check is None else check()


Factory = Callable[..., Method]


@dataclass(frozen=True)
class MethodInfo:
    """A registered method: ``factory(knowledge, delta=None, learning_rate=None) -> Method``."""

    name: str
    description: str
    factory: Factory


# -- the built-in methods --------------------------------------------------------------------
def _gradient_parameters(knowledge: Knowledge, delta, learning_rate, scale: float = 1.0):
    """Return (delta, lambda): the theory's optimum for the SNR (times ``scale``) unless given;
    per run (N,) arrays when the knowledge is per run."""
    if delta is None or learning_rate is None:
        snr = knowledge.snr_per_run * scale
        values, index = np.unique(np.atleast_1d(snr), return_inverse=True)
        opts = [optimal_parameters(float(v), knowledge.eps) for v in values]
        d_opt = np.array([o.delta for o in opts])[index].reshape(snr.shape)
        l_opt = np.array([o.learning_rate for o in opts])[index].reshape(snr.shape)
        delta = d_opt if delta is None else delta
        learning_rate = l_opt if learning_rate is None else learning_rate
    d = _validate.positive("delta", delta)
    lam = _validate.positive("learning_rate", learning_rate)
    return (float(d) if d.ndim == 0 else d), (float(lam) if lam.ndim == 0 else lam)


def paper(knowledge: Knowledge, delta=None, learning_rate=None) -> Method:
    """FiND-6 as in the paper: six-point stencil, optimal (delta, lambda) from Eq. 1."""
    d, lam = _gradient_parameters(knowledge, delta, learning_rate)
    return Method("FiND-6 (paper)", SixPointStencil(), GradientStep(lam), d, lam)


def tetrahedral(knowledge: Knowledge, delta=None, learning_rate=None) -> Method:
    """FiND-4: the tetrahedral stencil (its gradient noise is 1.5x the six-point one's)."""
    d, lam = _gradient_parameters(knowledge, delta, learning_rate, scale=1 / math.sqrt(1.5))
    return Method("FiND-4 tetrahedral", TetrahedralStencil(), GradientStep(lam), d, lam)


def lock_in(knowledge: Knowledge, delta=None, learning_rate=None) -> Method:
    """FiND-6 with a lock-in phase: constant lambda, then harmonic annealing near focus."""
    d, lam = _gradient_parameters(knowledge, delta, learning_rate)
    snr = knowledge.equivalent_snr
    tau = math.exp(d**2 / 2) / lam
    t_lock = 4 if snr >= 5 else int(math.ceil(12 / snr))
    return Method("FiND-6 lock-in", SixPointStencil(), lock_in_step(lam, t_lock, tau), d, lam)


def shot_noise(knowledge: Knowledge, delta=None, learning_rate=None) -> Method:
    """FiND-6 with (delta, lambda) optimal for Poisson noise (needs a photon number)."""
    if knowledge.photons is None:
        raise ValueError("method 'shot-noise' needs the noise as photons (Poisson counts)")
    if delta is None or learning_rate is None:
        opt = shot_noise_parameters(knowledge.photons, knowledge.background, knowledge.eps)
        delta = opt.delta if delta is None else delta
        learning_rate = opt.learning_rate if learning_rate is None else learning_rate
    return Method("FiND-6 shot-noise params", SixPointStencil(), GradientStep(learning_rate),
                  float(delta), float(learning_rate))


def _ml(name: str, stencil: Stencil, knowledge: Knowledge, delta) -> Method:
    rule = MaximumLikelihoodStep(**knowledge.noise_kw(), prior_sigma=1 / math.sqrt(3))
    return Method(name, stencil, rule, 1.0 if delta is None else float(delta), None, False)


def ml_six(knowledge: Knowledge, delta=None, learning_rate=None) -> Method:
    """The ML step on the six-point stencil around the focus."""
    return _ml("FiND-ML-6", SixPointStencil(), knowledge, delta)


def ml_four(knowledge: Knowledge, delta=None, learning_rate=None) -> Method:
    """The ML step on the tetrahedral stencil around the focus."""
    return _ml("FiND-ML-4", TetrahedralStencil(), knowledge, delta)


#: Equivalent SNR below which the placed ML step plans six samples per iteration (an opposite
#: pair per axis around one estimate) instead of one: the granularity no longer matters there,
#: and six per fit keep the O(samples^2) fitting cost of budgets of hundreds of measurements down.
SINGLE_POINT_SNR = 2.5
#: Posterior probability of the focus being in the zone above which the placed ML step keeps it
#: (and, in the hardware loops, declares "in zone").
KEEP_PROBABILITY = 0.97
#: The generic position prior when the start distance is not known: the emitter is within
#: 2 sigma of the start with 95 % probability (mu ~ N(start, (2 / chi_3(0.95))^2) per axis).
GENERIC_PRIOR_SIGMA = 2.0 / 2.7954840
#: Weight (pseudo-samples) of the prior of the measured noise dispersion (phi = 1).
NOISE_PRIOR_DOF = 16.0
#: An amplitude prior this wide means the emitter's brightness (and its intensity noise) is
#: practically unknown (a survey): the placed ML step then decides "in zone" only after a
#: full cycle of samples and one more, and three fits in a row sure of it, with a posterior
#: widened by the last fit's residuals
#: (``bench hardware``'s survey of flickering emitters: 5 of 60, then 4 of 200 declared
#: focused wrongly after 5-8 samples without them).
UNKNOWN_AMPLITUDE_SD = 0.5


def information_radius(knowledge: Knowledge) -> np.ndarray:
    """Return the sample radius |u| where one sample carries the most position information:
    1 for additive noise; for Poisson counts with N photons at the peak on B background
    argmax rho^2 g^2 / (g + B / N), g = exp(-rho^2 / 2) (1.41 for B = 0, 1.30 for B = 0.1 N),
    per run when the knowledge is."""
    if knowledge.photons is None:
        return np.asarray(1.0)
    ratio = np.atleast_1d(np.asarray(knowledge.background, float)
                          / np.asarray(knowledge.photons, float))
    rho = np.linspace(0.5, 2.5, 2001)
    g = np.exp(-0.5 * rho**2)
    best = rho[np.argmax(rho**2 * g**2 / (g + ratio[:, None]), axis=1)]
    return best.reshape(np.shape(np.asarray(knowledge.photons)))


def ml_placed(knowledge: Knowledge, delta=None, learning_rate=None, points: int | None = None
              ) -> Method:
    """The placed maximum-likelihood step (the default, chosen by ``bench compare`` and
    ``bench hardware`` under a user's knowledge).

    After every iteration it fits the Gaussian PSF (known width) and the emitter's amplitude
    to all samples so far by maximum likelihood under the noise model (Poisson counts on the
    measured background, or additive noise; the noise level itself measured from the
    residuals), samples next at estimate +- delta e_j (delta: where a sample carries the most
    position information, :func:`information_radius`), and moves the focus to the estimate
    unless the focus is already in the zone with posterior probability >= 97 % (which also
    declares it focused). ``points`` samples per iteration (default: 1 at equivalent SNR >=
    :data:`SINGLE_POINT_SNR`, else 6).
    """
    if points is None:
        points = 1 if knowledge.equivalent_snr >= SINGLE_POINT_SNR else 6
    # brightness unknown (a survey), or asked to be careful: no early, overconfident decision
    unknown = knowledge.careful or knowledge.amplitude_sd >= UNKNOWN_AMPLITUDE_SD
    shell = ({} if knowledge.start_distance_sd is None else
             dict(start_distance=knowledge.start_distance,
                  start_distance_sd=knowledge.start_distance_sd))
    prior = (GENERIC_PRIOR_SIGMA if knowledge.start_distance is None else
             max(knowledge.start_distance, 0.5) / math.sqrt(3.0))
    rule = PlacedMaximumLikelihoodStep(
        **knowledge.noise_kw(), fit_amplitude=not knowledge.amplitude_known,
        amplitude_prior_sd=knowledge.amplitude_sd, prior_sigma=prior, points=points,
        cycle="axes" if points % 2 else "pairs", keep_probability=KEEP_PROBABILITY,
        decide_probability=knowledge.zone_probability, sigma_spread=knowledge.sigma_spread,
        noise_prior_dof=NOISE_PRIOR_DOF, eps=knowledge.eps,
        careful=unknown, **shell)
    radius = information_radius(knowledge) if delta is None else np.asarray(delta, float)
    delta_value = float(radius) if radius.ndim == 0 else radius
    return Method(f"FiND-ML placed, {points} pt/it", RulePlacedStencil(rule), rule,
                  delta_value, None, False)


def kalman(knowledge: Knowledge, delta=None, learning_rate=None) -> Method:
    """Tracking: a blink-aware Kalman filter of position, drift velocity and per-axis amplitude
    (an on/off hidden Markov model over the counts weighs every sample; two dynamic models for
    a steady drift and a creep jump), one sample per measurement at the prediction +- delta
    e_j, the focus re-centred on the prediction every measurement
    (:mod:`~find_plugin.core.kalman`)."""
    rule = KalmanTracker(**knowledge.noise_kw())
    radius = information_radius(knowledge) if delta is None else np.asarray(delta, float)
    return Method("Kalman tracker", RulePlacedStencil(rule), rule,
                  float(radius) if radius.ndim == 0 else radius, None, False, tracks=True)


# -- the registry ----------------------------------------------------------------------------
_REGISTRY: dict[str, MethodInfo] = {}


def register_method(name: str, description: str, factory: Factory) -> MethodInfo:
    """Register ``factory`` under ``name`` (lower case, no spaces) and return its entry."""
    if not name or name != name.strip().lower() or " " in name:
        raise ValueError(f"method name must be lower case without spaces, got {name!r}")
    if name in _REGISTRY:
        raise ValueError(f"a method named {name!r} is already registered")
    info = MethodInfo(name, description, factory)
    _REGISTRY[name] = info
    return info


register_method("paper", "FiND-6 as in the paper: six points r +- delta e_j, "
                "D = lambda/(2 delta) sum (s+ - s-) e_j, (delta, lambda) from Eq. 1", paper)
register_method("tetrahedral", "FiND-4: the gradient step on four tetrahedral points",
                tetrahedral)
register_method("lock-in", "FiND-6 with a lock-in phase (harmonic learning-rate annealing)",
                lock_in)
register_method("shot-noise", "FiND-6 with (delta, lambda) optimal for Poisson counts",
                shot_noise)
register_method("ml-6", "maximum-likelihood PSF fit of all samples, six-point stencil", ml_six)
register_method("ml-4", "maximum-likelihood PSF fit of all samples, tetrahedral stencil",
                ml_four)
register_method("ml-placed", "maximum-likelihood PSF fit, each sample placed at the "
                "estimate +- 1 sigma where it carries the most information", ml_placed)
register_method("kalman", "tracking: a blink-aware Kalman filter of position and drift "
                "velocity (on/off model of the counts), one sample per measurement around the "
                "prediction", kalman)

#: The method the benchmarks (``find-plugin bench compare``, ``bench hardware``) select for
#: focusing.
DEFAULT_METHOD = "ml-placed"
#: The default for tracking: the paper's memoryless step, which keeps every blinking emitter.
#: "kalman" (blink-aware) tracks with ~3x less error (1.7/1.4/4.0 nm against 4.7/3.8/14 nm at
#: SNR 25, 5 nm/s) and keeps a 40 %-dark emitter at 0.999 of its intensity (paper: 0.87), but
#: lost 1 of 8 runs at 20 % dark / 20 ms on-times and at 67 % dark (``bench tracking``), so it
#: is not (yet) the default.
DEFAULT_TRACKING_METHOD = "paper"


def method_names() -> list[str]:
    """Return the registered method names, in registration order."""
    return list(_REGISTRY)


def method_info(name: str) -> MethodInfo:
    """Return the registry entry of ``name`` (ValueError listing the names if unknown)."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown focusing method {name!r}; choose one of "
                         f"{', '.join(_REGISTRY)}") from None


def is_model_based(name: str) -> bool:
    """Return whether the registered method ``name`` keeps an estimate of the emitter and
    takes no centre measurement (the ML steps, the Kalman tracker)."""
    return not make_method(name, Knowledge(photons=100.0, background=1.0)).wants_centre


def make_method(name: str, knowledge: Knowledge, **options) -> Method:
    """Build the registered method ``name`` for ``knowledge`` (``options``: e.g. ``delta``,
    ``learning_rate``; None means "from the theory")."""
    return method_info(name).factory(knowledge, **options)
