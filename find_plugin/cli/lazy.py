"""Import PyMeasure's experiment machinery for a command, without what no command uses.

``pymeasure.experiment`` imports ``pymeasure.experiment.experiment``, which imports IPython
(0.3-0.9 s, a third of a focus's start-up) for the notebook plots of its ``Experiment`` class.
No command uses that class, so :func:`import_experiment` imports the package with IPython held
back (PyMeasure itself treats a missing IPython as optional) and then lets IPython be imported
normally again, by anyone, later in the process.
"""

from __future__ import annotations

import logging
import sys


def import_experiment() -> None:
    """Import ``pymeasure.experiment`` without IPython (nothing if either is already in)."""
    if "pymeasure.experiment" in sys.modules or "IPython" in sys.modules:
        return
    quiet = logging.getLogger("pymeasure.experiment.experiment")  # "IPython could not be ..."
    was_disabled = quiet.disabled
    quiet.disabled = True
    sys.modules["IPython"] = None  # makes "from IPython import display" an ImportError
    try:
        import pymeasure.experiment  # noqa: F401
    finally:
        if sys.modules.get("IPython", 0) is None:
            del sys.modules["IPython"]
        quiet.disabled = was_disabled
