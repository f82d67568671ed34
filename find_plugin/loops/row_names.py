"""The names a survey gives the rows of emitters nobody listed, and the listed name each comes
from.

- A resolved pair's partner member gets ``<name>.b`` (``.c``, ... when that is listed already;
  ``.pair`` after ``.z``): :func:`~.survey_rows.partner_name`.
- A neighbour located beside a scan's candidate and queued gets ``<candidate>.n`` (``.n2``,
  ...): :mod:`.survey_beside`; its own pair partner ``<candidate>.n.b``.

A resumed survey keeps an earlier run's rows for the names it lists and for those derived from
them (:func:`listed_root`), so that no partner's or queued neighbour's row is lost on resume.
"""

from __future__ import annotations

import re

#: The partner suffixes, in the order they are given.
PARTNER_SUFFIXES = tuple("bcdefghijklmnopqrstuvwxyz") + ("pair",)
#: The suffix of a queued target's name (after the candidate's).
QUEUED_SUFFIX = ".n"

_DERIVED = re.compile(r"\.(?:[b-z]|pair|n\d*)$")


def listed_root(name: str) -> str:
    """The listed name a row name derives from: ``name`` without its partner and queued
    suffixes (``C012.n.b`` -> ``C012``; a name without any: itself)."""
    root = name
    while (m := _DERIVED.search(root)) and m.start() > 0:
        root = root[:m.start()]
    return root
