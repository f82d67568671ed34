"""Reports of finished runs: :func:`write_survey_report` writes a survey's self-contained HTML
report (figures embedded). Imported lazily, so that ``import find_plugin.reports`` does not load
matplotlib until a report is written."""

from __future__ import annotations

from typing import Any

__all__ = ["build_report_html", "read_candidates", "read_map", "read_survey_csv",
           "survey_summary", "write_survey_report"]

_HOME = {
    "build_report_html": "survey_report", "survey_summary": "summary",
    "write_survey_report": "survey_report", "read_candidates": "reader", "read_map": "reader",
    "read_survey_csv": "reader",
}


def __getattr__(name: str) -> Any:
    """Import the public functions from their modules on first use."""
    if name in _HOME:
        import importlib

        return getattr(importlib.import_module(f".{_HOME[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
