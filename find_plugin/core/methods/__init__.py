"""Focusing methods by name: the registry, what a method is told, and one module per method.

:mod:`.registry` (:func:`make_method`, :func:`method_info`, :func:`register_method`, the
defaults), :mod:`.knowledge` (:class:`Knowledge` and the parameters several methods derive from
it) and the built-in methods, each in its own module that registers it: :mod:`.paper`,
:mod:`.tetrahedral`, :mod:`.lock_in`, :mod:`.shot_noise`, :mod:`.ml_six`, :mod:`.ml_four`,
:mod:`.ml_placed` (the default), :mod:`.kalman_tracker`. Importing this package imports none
of them; the first question to the registry does (and the entry points of other packages).
"""

from .knowledge import (
    UNKNOWN_AMPLITUDE_SD,
    Knowledge,
    gradient_parameters,
    information_radius,
    sample_radius,
)
from .registry import (
    DEFAULT_METHOD,
    DEFAULT_TRACKING_METHOD,
    ENTRY_POINT_GROUP,
    FALLBACK_METHOD,
    Factory,
    Method,
    MethodInfo,
    is_model_based,
    make_method,
    method_info,
    method_names,
    register_method,
    registered_methods,
    unregister_method,
)

__all__ = [
    "DEFAULT_METHOD",
    "DEFAULT_TRACKING_METHOD",
    "ENTRY_POINT_GROUP",
    "FALLBACK_METHOD",
    "UNKNOWN_AMPLITUDE_SD",
    "Factory",
    "Knowledge",
    "Method",
    "MethodInfo",
    "gradient_parameters",
    "information_radius",
    "is_model_based",
    "make_method",
    "method_info",
    "method_names",
    "register_method",
    "registered_methods",
    "sample_radius",
    "unregister_method",
]
