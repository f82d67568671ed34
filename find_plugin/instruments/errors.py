"""The typed errors every instrument backend raises, so that layers above need no device names.

- :class:`CommunicationError`: a fault on the way to or from the instrument that one recovery
  attempt may mend (no reply, an unreadable reply, an unexpected latched device error);
  :class:`LinkLost` when the connection itself is gone.
- :class:`DetectorOverflow`: the counter saw more light than it can count: stop counting, never
  retry (the detector may be at risk).
- :class:`OpenFailed`: the instrument could not be opened; the message names the cause and what
  to try.
"""

from __future__ import annotations


class InstrumentError(Exception):
    """An instrument could not do what was asked (base class of the package's device errors)."""


class CommunicationError(InstrumentError):
    """A communication fault worth one recovery attempt (see the module docstring)."""


class LinkLost(CommunicationError, ConnectionError):
    """The connection to the instrument is gone (socket closed, serial port unplugged)."""


class DetectorOverflow(InstrumentError):
    """The photon counter overflowed or saw a rate it cannot count."""


class OpenFailed(InstrumentError):
    """An instrument could not be opened; ``address`` is what was tried, ``hint`` what to try."""

    def __init__(self, address: str, cause: str, hint: str = "") -> None:
        self.address = address
        self.cause = cause
        self.hint = hint
        super().__init__(f"{cause}" + (f"; {hint}" if hint else ""))
