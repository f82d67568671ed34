"""The registry of focusing methods: each a name, its traits (:class:`MethodInfo`) and a factory.

A factory takes what the instrument knows (:class:`~.knowledge.Knowledge`) and returns a
:class:`Method` ready for a :class:`~find_plugin.core.focuser.Focuser`. The Monte-Carlo
benchmarks, the simulator and the hardware loops all select methods by name through
:func:`make_method`, and ask :func:`method_info` (never a throwaway method) what a method is:
model-based, told an SNR, a tracker, with a centre measurement.

A method is one module that registers itself where it is defined::

    @register_method("my-method", "one line for --help", label="My method", model_based=True)
    def build(knowledge, delta=None, learning_rate=None) -> Method: ...

The built-in ones are the modules of :data:`BUILTIN_MODULES` in this package; methods of other
distributions are the entry points of group :data:`ENTRY_POINT_GROUP` (name = the method's
name, value = the module, or an object in it, whose import registers it). Both are imported on
the first question to the registry, not when this module is imported, so that a method module
can import this one without a cycle.
"""

from __future__ import annotations

import functools
import importlib
import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata

import numpy as np

from ..focuser import Focuser
from ..rules import CAPABILITIES, UpdateRule
from ..stencils import Stencil
from .knowledge import Knowledge

log = logging.getLogger(__name__)

#: The method the benchmarks (``find-plugin bench compare``, ``bench hardware``) select for
#: focusing.
DEFAULT_METHOD = "ml-placed"
#: The default for tracking: the blink-aware Kalman tracker (``bench tracking``, SNR 25, 5 nm/s:
#: 1.4/1.4/3.7 nm RMS against FiND-6's 4.5/3.8/13.8 nm, within 1.2x of the bound of such runs;
#: every blinking emitter kept at >= 0.999 of its intensity, FiND-6 0.83-0.93; mean intensity
#: 0.9 up to 730 nm/s of drift, FiND-6 227 nm/s).
DEFAULT_TRACKING_METHOD = "kalman"

#: The model-free method a model-based run continues with when its fit contradicts the
#: calibration (:meth:`Method.fit_conflict`): FiND-6 needs no PSF model.
FALLBACK_METHOD = "paper"

#: The built-in methods' modules (in this package), in the order the registry lists them.
BUILTIN_MODULES = ("paper", "tetrahedral", "lock_in", "shot_noise", "ml_six", "ml_four",
                   "ml_placed", "kalman_tracker")
#: The entry-point group through which other distributions add methods.
ENTRY_POINT_GROUP = "find_plugin.methods"


@dataclass
class Method:
    """A focusing method ready for a :class:`Focuser` (build a fresh one per Focuser: rules keep
    per-run memory).

    ``label``: what tables and plots call it (e.g. "FiND-6 (paper)"); ``name``: its registry
    name ("paper"; set by :func:`make_method`, "" for a method built by hand). ``delta``: step
    size or sample radius (normalised); ``learning_rate``: the gradient methods' lambda (None
    for model-based ones); ``wants_centre``: the method's in-zone evidence is the intensity at
    the focus, so a hardware loop measures there after each iteration; ``tracks``: the method
    follows a moving emitter and starts from a focus (a tracking loop acquires one first).
    :func:`make_method` sets ``name``, ``wants_centre`` and ``tracks`` from the registry.

    The rule's optional capabilities (:class:`~find_plugin.core.rules.RuleCapabilities`) are
    read here, each with its default, so that callers ask the method, never the rule.
    """

    label: str
    stencil: Stencil
    rule: UpdateRule
    delta: float
    learning_rate: float | None = None
    wants_centre: bool = True
    tracks: bool = False  # follows a moving emitter from a focus (start it focused)
    name: str = ""

    def focuser(self, start, **kwargs) -> Focuser:
        """Return a Focuser running this method from ``start`` (``kwargs`` go to Focuser)."""
        return Focuser(start, delta=self.delta, stencil=self.stencil, rule=self.rule, **kwargs)

    def _capability(self, name: str):
        return getattr(self.rule, name, CAPABILITIES[name])

    @property
    def estimate(self) -> np.ndarray | None:
        """Get the (N, 3) emitter-position estimate of a model-based method (None otherwise)."""
        return self._capability("estimate")

    def posterior(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Return (estimate (N, 3), covariance (N, 3, 3)) of a model-based method after its
        first fit; None for a method without an estimate (or before the first fit)."""
        covariance = self._capability("covariance")
        if self.estimate is None or covariance is None:
            return None
        return self.estimate, covariance()

    def fit_conflict(self) -> list[str] | None:
        """Return, per run, why a model-based method's fit no longer describes the counts (""
        while it does; see :meth:`~find_plugin.core.likelihood.MaximumLikelihoodStep.fit_conflict`),
        or None for a method without such a check."""
        check = self._capability("fit_conflict")
        return None if check is None else check()

    @property
    def amplitude(self) -> np.ndarray | None:
        """Get the (N,) emitter amplitude the rule estimates (units of I_max), or None."""
        return self._capability("amplitude")

    @property
    def flicker(self) -> np.ndarray | None:
        """Get the (N,) relative brightness noise per sample beyond the noise model (flicker,
        technical noise) a model-based method measured in its counts, or None (it assumes its
        noise model)."""
        return self._capability("flicker")

    @property
    def flicker_samples(self) -> np.ndarray | int:
        """Get the (N,) samples :attr:`flicker` rests on (0 without it)."""
        return self._capability("flicker_samples")

    @property
    def fits_amplitude(self) -> bool:
        """Get whether the rule fits the amplitude (False: the calibrated I_max is known)."""
        return bool(self._capability("fit_amplitude"))

    @property
    def sigma_spread(self) -> float:
        """Get the relative PSF-sigma uncertainty the rule's decisions allow for (0: none)."""
        return float(self._capability("sigma_spread"))

    @property
    def decide_probability(self) -> float | None:
        """Get the in-zone probability at which the rule declares "in zone" (None: it does
        not decide from a posterior)."""
        return self._capability("decide_probability")

    @property
    def can_decide(self) -> bool:
        """Get whether every run has seen enough to decide "in zone" at all."""
        return bool(np.all(self._capability("can_decide")))


Factory = Callable[..., Method]


@dataclass(frozen=True)
class MethodInfo:
    """A registered method and its traits, known without building it.

    ``factory(knowledge, delta=None, learning_rate=None) -> Method``; ``label``: its display
    name in tables; ``model_based``: it keeps an estimate of the emitter (posterior, fit check,
    finishes at its estimate); ``needs_snr``: it chooses its parameters from an SNR (a user
    tells it one; an auto-calibration's measured SNR reaches it); ``needs_photons``: it needs the
    noise as photon counts (no SNR-only knowledge); ``tracks``: it follows a moving emitter from
    a focus; ``wants_centre``: a hardware loop measures at the focus after every iteration
    (default: not model-based); ``origin``: the module that registered it.
    """

    name: str
    description: str
    factory: Factory
    label: str = ""
    model_based: bool = False
    needs_snr: bool = False
    needs_photons: bool = False
    tracks: bool = False
    wants_centre: bool | None = None
    origin: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        if self.wants_centre is None:
            object.__setattr__(self, "wants_centre", not self.model_based)
        if not self.label:
            object.__setattr__(self, "label", self.name)
        if not self.origin:
            object.__setattr__(self, "origin", getattr(self.factory, "__module__", ""))


_REGISTRY: dict[str, MethodInfo] = {}
_BROKEN: dict[str, str] = {}  # entry-point name -> why it did not load
_LOAD_LOCK = threading.RLock()
_loading = {"state": "no"}  # "no", "loading" (this thread, re-entered), "done"


def register_method(name: str, description: str, factory: Factory | None = None, **traits):
    """Register a method under ``name`` (lower case, no spaces) with ``traits`` (the fields of
    :class:`MethodInfo`). With a ``factory``: register it and return its :class:`MethodInfo`;
    without: return a decorator that registers the function it decorates (and returns it
    wrapped, so that calling it directly also gives the registry's name and traits)."""
    if not name or name != name.strip().lower() or " " in name:
        raise ValueError(f"method name must be lower case without spaces, got {name!r}")
    if factory is None:
        def decorate(function: Factory) -> Factory:
            info = register_method(name, description, function, **traits)

            @functools.wraps(function)
            def build(*args, **kwargs) -> Method:  # called directly, as by make_method
                return _stamped(info, function(*args, **kwargs))
            return build
        return decorate
    if name in _REGISTRY:
        raise ValueError(f"a method named {name!r} is already registered "
                         f"(by {_REGISTRY[name].origin})")
    info = MethodInfo(name, description, factory, **traits)
    _REGISTRY[name] = info
    return info


def unregister_method(name: str) -> None:
    """Remove the method ``name`` (tests, plugins)."""
    _REGISTRY.pop(name, None)


def _load_all() -> None:
    """Import the built-in method modules and the entry points, once (thread-safe)."""
    if _loading["state"] == "done":
        return
    with _LOAD_LOCK:
        if _loading["state"] != "no":  # done meanwhile, or re-entered while loading
            return
        _loading["state"] = "loading"
        try:
            for module in BUILTIN_MODULES:
                importlib.import_module(f"{__package__}.{module}")
            for entry in metadata.entry_points(group=ENTRY_POINT_GROUP):
                _load_entry_point(entry)
        finally:
            _loading["state"] = "done"


def _load_entry_point(entry: metadata.EntryPoint) -> None:
    """Import one entry point; it registers its method (or is a :class:`MethodInfo`)."""
    if entry.name in _REGISTRY:
        log.warning("method entry point %r (%s) ignored: %r is already registered by %s",
                    entry.name, entry.value, entry.name, _REGISTRY[entry.name].origin)
        return
    try:
        loaded = entry.load()
    except Exception as exc:  # noqa: BLE001 - another package's fault must not stop ours
        _BROKEN[entry.name] = f"its entry point {entry.value} failed to load: {exc}"
        log.warning("method %r: %s", entry.name, _BROKEN[entry.name])
        return
    if entry.name not in _REGISTRY and isinstance(loaded, MethodInfo):
        _REGISTRY[entry.name] = loaded
    if entry.name not in _REGISTRY:
        _BROKEN[entry.name] = (f"its entry point {entry.value} registered no method of that "
                               "name (decorate the factory with @register_method)")
        log.warning("method %r: %s", entry.name, _BROKEN[entry.name])


def unavailable_methods() -> dict[str, str]:
    """Return the methods other distributions declare that did not load: name -> why."""
    _load_all()
    return dict(_BROKEN)


def _order(info: MethodInfo) -> int:
    module = info.origin.rpartition(".")[2]
    inside = info.origin.startswith(f"{__package__}.") and module in BUILTIN_MODULES
    return BUILTIN_MODULES.index(module) if inside else len(BUILTIN_MODULES)


def registered_methods() -> list[MethodInfo]:
    """Return every registered method: the built-in ones in :data:`BUILTIN_MODULES` order, then
    the others in the order they registered."""
    _load_all()
    return sorted(_REGISTRY.values(), key=_order)  # stable: registration order within a rank


def method_names() -> list[str]:
    """Return the registered method names (:func:`registered_methods` order)."""
    return [info.name for info in registered_methods()]


def method_info(name: str) -> MethodInfo:
    """Return the registry entry of ``name`` (ValueError listing the names if unknown)."""
    _load_all()
    try:
        return _REGISTRY[name]
    except KeyError:
        why = f" ({name!r} is installed but {_BROKEN[name]})" if name in _BROKEN else ""
        raise ValueError(f"unknown focusing method {name!r}; choose one of "
                         f"{', '.join(method_names())}{why}") from None


def is_model_based(name: str) -> bool:
    """Return whether the registered method ``name`` keeps an estimate of the emitter and
    takes no centre measurement (the ML steps, the Kalman tracker)."""
    return method_info(name).model_based


def make_method(name: str, knowledge: Knowledge, **options) -> Method:
    """Build the registered method ``name`` for ``knowledge`` (``options``: e.g. ``delta``,
    ``learning_rate``; None means "from the theory"); its ``name``, ``wants_centre`` and
    ``tracks`` are the registry's."""
    info = method_info(name)
    return _stamped(info, info.factory(knowledge, **options))


def _stamped(info: MethodInfo, method: Method) -> Method:
    """Return ``method`` with the registry's name and traits."""
    if not isinstance(method, Method):
        raise TypeError(f"the factory of method {info.name!r} ({info.origin}) returned "
                        f"{type(method).__name__}, not a Method")
    method.name, method.wants_centre, method.tracks = info.name, info.wants_centre, info.tracks
    return method
