"""The backend registry: which driver opens a stage or counter address, chosen by its scheme.

An address's scheme is what :func:`~.transport.address_kind` returns: ``socket`` (pyserial
``socket://host:port``), ``serial`` (``/dev/ttyUSB0``, ``COM3``), ``visa`` (``TCPIP::...``,
``GPIB0::23::INSTR``) or any ``<scheme>://`` a backend registers. The built-in backends are the
PI E-727 (GCS 2.0) for stages and the SRS SR400 for counters on the three transport schemes.

Adding a counter backend (an NI-DAQmx counter input, a Swabian Time Tagger) is one module with
an opener ``open_x(address, *, timeout_s, wrap_link) -> Counter`` and one line: in this package
a line at the end of this module::

    register_counter("ni-daqmx", "find_plugin.instruments.nidaq:open_counter", "NI-DAQmx")

and in another distribution an entry point of group :data:`ENTRY_POINT_GROUP` named
``<role>.<scheme>`` (``counter.ni-daqmx = nidaq_backend:open_counter``), registered on the first
question to the registry without importing the module. A scheme is that of RFC 3986 (a letter,
then letters, digits, ``+``, ``-``, ``.``).

Openers may be given as callables or as ``"module:function"`` strings (imported when first
used, so that checking an address imports no driver). Every opener raises
:class:`~.errors.OpenFailed` with the cause in one line when the device cannot be opened.
Times in s.
"""

from __future__ import annotations

import importlib
import logging
import re
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from .interfaces import Counter, Stage
from .transport import LinkWrapper, address_kind

#: Read timeout of every instrument exchange (s). The E-727 answers in a few ms (TCP or
#: 115200 baud) and the SR400 in ~10 ms at 9600 baud; a lost reply costs two timeouts in the
#: drivers (the query and its error check), a recovery one more, a repeated call two: < 1 s.
DEFAULT_TIMEOUT_S = 0.2

Opener = Callable[..., Any]
#: The entry-point group through which other distributions add backends.
ENTRY_POINT_GROUP = "find_plugin.backends"
ROLES = ("stage", "counter")
_SCHEME = re.compile(r"^[a-z][a-z0-9+.-]*$")  # RFC 3986, as transport.address_kind reads it

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Backend:
    """A registered driver: ``opener(address, *, timeout_s, wrap_link) -> Stage | Counter``."""

    role: str
    scheme: str
    opener: Opener | str
    description: str

    def open(self, address: str, **options: Any) -> Any:
        """Open ``address`` with this backend (``options``: ``timeout_s``, ``wrap_link``)."""
        opener = self.opener
        if isinstance(opener, str):
            module, _, name = opener.partition(":")
            opener = getattr(importlib.import_module(module), name)
        return opener(address, **options)


_BACKENDS: dict[tuple[str, str], Backend] = {}
_entry_points = {"loaded": False}
_LOAD_LOCK = threading.Lock()


def _register(role: str, scheme: str, opener: Opener | str, description: str) -> Backend:
    scheme = scheme.strip().lower()
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    if not _SCHEME.match(scheme):
        raise ValueError(f"scheme must be a letter followed by letters, digits, '+', '-' or "
                         f"'.', got {scheme!r}")
    backend = Backend(role, scheme, opener, description)
    _BACKENDS[(role, scheme)] = backend
    return backend


def _load_entry_points() -> None:
    """Register the backends other distributions declare (once; no module is imported)."""
    with _LOAD_LOCK:
        if _entry_points["loaded"]:
            return
        from importlib import metadata

        for entry in metadata.entry_points(group=ENTRY_POINT_GROUP):
            _add_entry_point(entry)
        _entry_points["loaded"] = True


def _add_entry_point(entry) -> None:
    role, _, scheme = entry.name.partition(".")
    origin = getattr(entry.dist, "name", None) or entry.value
    if (role, scheme.lower()) in _BACKENDS:
        log.warning("backend entry point %r of %s ignored: a %s backend for %s:// is already "
                    "registered", entry.name, origin, role, scheme)
        return
    try:
        _register(role, scheme, entry.value, f"from {origin} ({entry.value})")
    except ValueError as exc:
        log.warning("backend entry point %r of %s ignored: %s (name it <role>.<scheme>, role "
                    "stage or counter)", entry.name, origin, exc)


def registered_backends() -> list[Backend]:
    """Return every registered backend (built-in first, then those of other packages)."""
    _load_entry_points()
    return list(_BACKENDS.values())


def register_stage(scheme: str, opener: Opener | str, description: str) -> Backend:
    """Register ``opener`` for stage addresses of ``scheme`` (replacing an earlier one)."""
    return _register("stage", scheme, opener, description)


def register_counter(scheme: str, opener: Opener | str, description: str) -> Backend:
    """Register ``opener`` for counter addresses of ``scheme`` (replacing an earlier one)."""
    return _register("counter", scheme, opener, description)


def unregister(role: str, scheme: str) -> None:
    """Remove the ``role`` ("stage"/"counter") backend of ``scheme`` (tests, plugins)."""
    _BACKENDS.pop((role, scheme.lower()), None)


def schemes(role: str) -> list[str]:
    """Return the address schemes registered for ``role``."""
    return [b.scheme for b in registered_backends() if b.role == role]


def backend_for(role: str, address: str) -> Backend:
    """Return the backend that opens ``address`` as a ``role``; ValueError naming the accepted
    forms otherwise (no I/O)."""
    scheme = address_kind(address)
    _load_entry_points()
    try:
        return _BACKENDS[(role, scheme)]
    except KeyError:
        raise ValueError(f"no {role} backend for {scheme}:// addresses such as {address!r} "
                         f"(known: {', '.join(schemes(role))})") from None


def open_stage(address: str, *, timeout_s: float = DEFAULT_TIMEOUT_S,
               wrap_link: LinkWrapper | None = None) -> Stage:
    """Open the stage at ``address`` with its registered backend."""
    return backend_for("stage", address).open(address.strip(), timeout_s=timeout_s,
                                             wrap_link=wrap_link)


def open_counter(address: str, *, timeout_s: float = DEFAULT_TIMEOUT_S,
                 wrap_link: LinkWrapper | None = None) -> Counter:
    """Open the counter at ``address`` with its registered backend."""
    return backend_for("counter", address).open(address.strip(), timeout_s=timeout_s,
                                               wrap_link=wrap_link)


#: The address schemes the E-727 and SR400 drivers open (each for both roles).
BUILTIN_SCHEMES = ("socket", "serial", "visa")

for _scheme in BUILTIN_SCHEMES:
    register_stage(_scheme, "find_plugin.instruments.gcs_stage:open_gcs_stage",
                   "PI E-727 piezo controller (GCS 2.0)")
    register_counter(_scheme, "find_plugin.instruments.sr400_counter:open_sr400_counter",
                     "SRS SR400 photon counter")
