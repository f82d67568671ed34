"""``python -m find_plugin.cli`` is the ``find-plugin`` command."""

import sys

from . import main

sys.exit(main())
