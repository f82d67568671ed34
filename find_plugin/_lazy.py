"""A package's names imported from their modules when first used (PEP 562).

``__getattr__, __dir__ = lazy_attributes(__name__, {"Name": "module", ...})`` in a package's
``__init__``: ``package.Name`` (and ``from package import Name``) imports ``package.module``
then, and only then, so importing the package (or one of its modules) does not import the others.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Mapping


def lazy_attributes(package: str, where: Mapping[str, str]
                    ) -> tuple[Callable[[str], object], Callable[[], list[str]]]:
    """Return the ``__getattr__`` and ``__dir__`` of ``package`` for the names in ``where``
    (name -> the submodule that defines it); a name is kept in the package once imported."""

    def __getattr__(name: str):
        module = where.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{module}"), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> list[str]:
        return sorted({*vars(sys.modules[package]), *where})

    return __getattr__, __dir__
