"""``python -m find_plugin.reports CSV``: the ``find-plugin report`` command (report_cli)."""

import sys

from .report_cli import main

sys.exit(main())
