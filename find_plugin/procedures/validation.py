"""Validation of procedure parameters: every bad value refused with its name and allowed range.

Stricter than PyMeasure's own conversion: NaN and infinity are refused, an integer parameter
refuses 2.5 instead of truncating it, a boolean refuses anything but true/false/0/1, and text
must fit a CSV header line.
"""

from __future__ import annotations

import math
import unicodedata

import numpy as np
from pymeasure.experiment import (
    BooleanParameter,
    FloatParameter,
    IntegerParameter,
    ListParameter,
    Parameter,
)


class _AutoText:
    """A number parameter whose one sentinel value (``auto_value``, e.g. -1) means what no number
    says ("the stage's z", "auto"): the CSV header shows ``auto_text`` for it, not the
    sentinel, and a header read back (PyMeasure's ``Results.load``) takes the text as that
    value. Inputs and the command line still give the number."""

    def __init__(self, name, *args, auto_value, auto_text: str, **kwargs) -> None:
        self.auto_value, self.auto_text = auto_value, str(auto_text)
        super().__init__(name, *args, **kwargs)

    def convert(self, value):
        if isinstance(value, str) and value.strip() == self.auto_text:
            return self.auto_value
        return super().convert(value)

    def __str__(self) -> str:
        if self.is_set() and self.value == self.auto_value:
            return self.auto_text
        return super().__str__()


class AutoFloatParameter(_AutoText, FloatParameter):
    """A FloatParameter with a sentinel written as text (see :class:`_AutoText`)."""


class AutoIntegerParameter(_AutoText, IntegerParameter):
    """An IntegerParameter with a sentinel written as text (see :class:`_AutoText`)."""


class ParameterError(ValueError):
    """A procedure parameter is missing or outside what it allows.

    Attributes: ``parameter`` (attribute name, e.g. ``"dwell"``), ``label`` (the name shown in the
    window, e.g. ``"Dwell"``), ``value`` (what was given) and ``allowed`` (a human description
    of the allowed values, with units).
    """

    def __init__(self, parameter: str, label: str, value: object, allowed: str) -> None:
        self.parameter = parameter
        self.label = label
        self.value = value
        self.allowed = allowed
        super().__init__(f"{label} ({parameter}) = {value!r}: must be {allowed}")


def _range_text(parameter, kind: str) -> str:
    units = f" {parameter.units}" if getattr(parameter, "units", None) else ""
    if isinstance(parameter, IntegerParameter):  # 2147483647, not 2.14748e+09
        return f"{kind} in [{int(parameter.minimum)}, {int(parameter.maximum)}]{units}"
    return f"{kind} in [{parameter.minimum:g}, {parameter.maximum:g}]{units}"


def _number(name: str, parameter, value, integer: bool):
    """Return ``value`` as a finite float/int inside the parameter's range (ParameterError)."""
    kind = "an integer" if integer else "a finite number"
    allowed = _range_text(parameter, kind)
    raw = value
    if isinstance(value, bool):
        raise ParameterError(name, parameter.name, raw, allowed)
    if isinstance(value, str):
        text, _, units = value.strip().partition(" ")
        if units and units != getattr(parameter, "units", None):
            raise ParameterError(name, parameter.name, raw,
                                 allowed + f" (units {units!r} do not match)")
        value = text
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise ParameterError(name, parameter.name, raw, allowed) from None
    if not math.isfinite(number) or (integer and number != int(number)):
        raise ParameterError(name, parameter.name, raw, allowed)
    if not parameter.minimum <= number <= parameter.maximum:
        raise ParameterError(name, parameter.name, raw, allowed)
    return int(number) if integer else number


def check_text(name: str, label: str, value: object, max_length: int = 1000,
               forbidden: str = "") -> str:
    """Return ``value`` stripped if it is text fit for a PyMeasure CSV header line.

    Refuses (ParameterError) non-strings, control characters (newlines, tabs, NUL: they would
    break the header), the characters in ``forbidden`` and more than ``max_length`` characters.
    """
    extra = "".join(f", {c!r}" for c in forbidden)
    allowed = f"text of at most {max_length} characters without control characters{extra}"
    if not isinstance(value, str):
        raise ParameterError(name, label, value, allowed)
    text = value.strip()
    if (len(text) > max_length or any(c in text for c in forbidden)
            or any(unicodedata.category(c) == "Cc" for c in text)):
        raise ParameterError(name, label, value, allowed)
    return text


def _boolean(name: str, parameter: Parameter, value: object) -> bool:
    """``value`` as a bool: a bool, "true"/"false" or 0/1 (ParameterError otherwise)."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, str) and value.strip().lower() in ("true", "false"):
        return value.strip().lower() == "true"
    if isinstance(value, (int, float)) and value in (0, 1):
        return bool(value)
    raise ParameterError(name, parameter.name, value, "true or false")


def validate_parameter(name: str, parameter: Parameter, value: object) -> object:
    """Return ``value`` converted for ``parameter`` (attribute ``name``); ParameterError naming
    the parameter and its allowed values (range and units) otherwise.

    Stricter than PyMeasure's own conversion: NaN and infinity are refused, an integer
    parameter refuses 2.5 instead of truncating it, and a boolean refuses anything but
    true/false/0/1.
    """
    if value is None:
        raise ParameterError(name, parameter.name, value, "a value (it is not set)")
    if isinstance(parameter, _AutoText) and isinstance(value, str) and (
            value.strip() == parameter.auto_text):
        return parameter.auto_value
    if isinstance(parameter, BooleanParameter):
        return _boolean(name, parameter, value)
    if isinstance(parameter, IntegerParameter):
        return _number(name, parameter, value, integer=True)
    if isinstance(parameter, FloatParameter):
        return _number(name, parameter, value, integer=False)
    if isinstance(parameter, ListParameter):
        choices = [str(c) for c in parameter.choices]
        if str(value) not in choices:
            raise ParameterError(name, parameter.name, value, "one of " + ", ".join(choices))
        return parameter.convert(value)
    return check_text(name, parameter.name, value)
