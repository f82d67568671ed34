"""The one resolver of a run's focusing parameters from a :class:`Calibration`.

Everything that runs a method on an instrument (the hardware loops, the Procedures, the
windows' force map) asks :func:`resolve_parameters` for the step size delta, the learning rate
lambda, the SNR they were chosen for and the step cap; nothing else computes them. "Auto"
(``None``, 0 or ``"auto"``) means: from the theory (:mod:`~find_plugin.core.theory`) for the SNR,
which defaults to the calibration's shot-noise SNR.

The noise model a method is told (:class:`~find_plugin.core.methods.Knowledge`): an SNR the user
gives is the paper's additive noise at that SNR; otherwise photon counts (Poisson) at the
calibrated I_max and background. An SNR *measured* by the auto-calibration (``measured_snr``)
goes only to the methods whose step size and learning rate come from an SNR (FiND-6 "paper",
"tetrahedral", "lock-in": :func:`takes_snr`); the model-based ones ("ml-placed", ...) and
"shot-noise" keep the photon counts of the measured calibration.

Units: delta and lambda normalised (per-axis PSF sigma, intensity / I_max), step caps in µm.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .calibration import Calibration
from .methods import Knowledge, Method, MethodInfo, make_method, method_info

#: A given SNR may exceed the calibration's shot-noise limit N / sqrt(N + B) by this factor (the
#: calibration's I_max may be off); beyond it the two contradict each other.
SNR_SLACK = 2.0


def is_auto(value) -> bool:
    """Return whether ``value`` asks for the theory's choice (None, 0 or "auto")."""
    if value is None:
        return True
    if isinstance(value, str):
        return value.strip().lower() == "auto"
    return value == 0


@dataclass(frozen=True)
class RunParameters:
    """The resolved focusing parameters of one run.

    ``delta``: normalised step size (gradient methods) or sample radius (model-based ones);
    ``learning_rate``: normalised lambda (None for methods without one); ``snr``: the SNR the
    parameters were chosen for; ``max_step_um``: cap on the focus displacement per iteration;
    ``move_cap_um``: the longest legitimate single move between two measurements.
    """

    method: str
    delta: float
    learning_rate: float | None
    snr: float
    eps: float
    max_step_um: float
    move_cap_um: float
    knowledge: Knowledge
    measured_snr: float | None = None  # an auto-calibration's SNR (see the module docstring)
    # the Method built while resolving, handed to the first build() (not copied by replace())
    _unused: list = field(default_factory=list, init=False, repr=False, compare=False)

    @property
    def info(self) -> MethodInfo:
        """Get the method's registry entry: its traits, without building it."""
        return method_info(self.method)

    def build(self) -> Method:
        """Return a fresh :class:`Method` with these parameters (one per Focuser): the first
        call hands over the one built while resolving them, later calls build anew."""
        if self._unused:
            return self._unused.pop()
        return make_method(self.method, self.knowledge, delta=self.delta,
                           learning_rate=self.learning_rate)

    def with_method(self, method: str, calibration: Calibration) -> RunParameters:
        """Return the parameters of another method for the same knowledge and step cap (its
        own delta and lambda from the theory), e.g. the focusing method a tracker acquires
        with."""
        knowledge = self.knowledge
        if self.measured_snr is not None:  # each method its own noise model (module docstring)
            photons = replace(knowledge, snr=None, photons=calibration.photons_at_peak,
                              background=calibration.background_cps * calibration.dwell_s)
            knowledge = _noise_knowledge(method, photons, self.measured_snr)
        built = make_method(method, knowledge)
        d = float(built.delta)
        cap = float(self.max_step_um + 2.0 * np.max(calibration.delta_um(d)))
        return _resolved(built, RunParameters(
            method=method, delta=d, learning_rate=built.learning_rate,
            snr=float(knowledge.equivalent_snr) if self.measured_snr is not None else self.snr,
            eps=self.eps, max_step_um=self.max_step_um, move_cap_um=cap, knowledge=knowledge,
            measured_snr=self.measured_snr))


def _resolved(built: Method, params: RunParameters) -> RunParameters:
    """Return ``params`` holding ``built`` (the method they were resolved with) for their first
    :meth:`~RunParameters.build`."""
    params._unused.append(built)
    return params


def takes_snr(method: str) -> bool:
    """Return whether the registered ``method`` chooses its parameters from an SNR
    (:attr:`~find_plugin.core.methods.MethodInfo.needs_snr`: a gradient method that accepts the
    paper's additive-noise knowledge), so that an SNR the auto-calibration measured should
    reach it; False for the model-based methods (they model the photon counts) and for those
    that need photon numbers ("shot-noise")."""
    return method_info(method).needs_snr


def _noise_knowledge(method: str, photons: Knowledge, measured_snr: float | None) -> Knowledge:
    """Return the photon-count knowledge, or the measured SNR for a method that takes one."""
    if measured_snr is None or not takes_snr(method):
        return photons
    return replace(photons, snr=float(measured_snr), photons=None, background=0.0)


def resolve_parameters(calibration: Calibration, method: str = "paper", *, snr=None,
                       delta=None, learning_rate=None, eps: float = 0.1,
                       max_step_um: float = 0.5, measured_snr: float | None = None,
                       **knowledge) -> RunParameters:
    """Return the :class:`RunParameters` of ``method`` for ``calibration``.

    ``snr``, ``delta``, ``learning_rate``: values, or auto (None, 0, "auto"). ``measured_snr``:
    the SNR an auto-calibration measured along with ``calibration`` (used only when ``snr`` is
    auto, and only by a method that :func:`takes_snr`; see the module docstring). ``knowledge``:
    further :class:`~find_plugin.core.methods.Knowledge` fields (e.g. ``amplitude_sd=1.0`` for
    emitters of unknown brightness). Raises ValueError naming the parameter for a value that
    is not finite and > 0, or an unknown method.
    """
    method_info(method)  # ValueError listing the methods
    if measured_snr is not None and is_auto(snr):
        measured_snr = _positive("measured_snr", measured_snr)
    else:
        measured_snr = None
    snr_value = calibration.shot_noise_snr if is_auto(snr) else _positive("snr", snr)
    if measured_snr is not None and takes_snr(method):
        snr_value = measured_snr
    limit = calibration.shot_noise_snr
    if snr_value > SNR_SLACK * limit:
        raise ValueError(
            f"snr {snr_value:g} is above what the calibration allows: I_max "
            f"{calibration.peak_rate_cps:g} cps x dwell {calibration.dwell_s:g} s = "
            f"{calibration.photons_at_peak:.3g} photons at the peak give a shot-noise SNR of "
            f"at most {limit:.3g}; lengthen the dwell or lower the SNR")
    if not (np.isfinite(max_step_um) and max_step_um > 0):
        raise ValueError(f"max_step_um must be > 0 µm, got {max_step_um!r}")
    d = None if is_auto(delta) else _positive("delta", delta, "(normalised)")
    lam = None if is_auto(learning_rate) else _positive("learning_rate", learning_rate,
                                                         "(normalised)")
    # auto SNR: the calibration's shot-noise model (Poisson counts at the calibrated I_max and
    # background); a given SNR: the paper's additive noise at that SNR
    knowledge_ = (_noise_knowledge(method, Knowledge(
        photons=calibration.photons_at_peak,
        background=calibration.background_cps * calibration.dwell_s, eps=eps, **knowledge),
        measured_snr) if is_auto(snr) else Knowledge(snr=snr_value, eps=eps, **knowledge))
    built = make_method(method, knowledge_, delta=d, learning_rate=lam)
    d_used = float(built.delta)
    cap = float(max_step_um + 2.0 * np.max(calibration.delta_um(d_used)))
    return _resolved(built, RunParameters(
        method=method, delta=d_used, learning_rate=built.learning_rate, snr=float(snr_value),
        eps=float(eps), max_step_um=float(max_step_um), move_cap_um=cap, knowledge=knowledge_,
        measured_snr=measured_snr))


def _positive(name: str, value, unit: str = "") -> float:
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = float("nan")
    if not (np.isfinite(number) and number > 0):
        unit = f" {unit}" if unit else ""
        raise ValueError(f"{name} must be > 0{unit}, got {value!r}")
    return number
