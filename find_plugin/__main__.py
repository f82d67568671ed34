"""``python -m find_plugin`` is the ``find-plugin`` command."""

import sys

from .cli import main

sys.exit(main())
