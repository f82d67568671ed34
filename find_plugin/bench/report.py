"""Markdown and JSON output shared by the benchmarks."""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path


def _cell(value) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if math.isnan(value):
            return "–"
        if math.isinf(value):
            return "∞"
        if value != 0 and (abs(value) < 1e-3 or abs(value) >= 1e5):
            return f"{value:.3g}"
        return f"{value:.4g}"
    return str(value)


def markdown_table(rows: Sequence[dict], columns: Sequence[str] | None = None) -> str:
    """Return ``rows`` (dicts) as a GitHub markdown table, columns in the given order."""
    if not rows:
        return "(no rows)\n"
    columns = list(columns or rows[0].keys())
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        lines.append("| " + " | ".join(_cell(row.get(c, "")) for c in columns) + " |")
    return "\n".join(lines) + "\n"


def write_json(path: str | Path, payload: dict) -> Path:
    """Write ``payload`` as indented JSON (NaN/inf as null) and return the path."""

    def clean(obj):
        if isinstance(obj, float) and not math.isfinite(obj):
            return None
        if isinstance(obj, dict):
            return {k: clean(v) for k, v in obj.items()}
        if isinstance(obj, list | tuple):
            return [clean(v) for v in obj]
        return obj

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(clean(payload), indent=2) + "\n", encoding="utf-8")
    return path


def publish(text: str, payload: dict, json_path: str | Path | None = None,
            markdown_path: str | Path | None = None) -> None:
    """Print the markdown ``text``; also write it and the JSON ``payload`` where asked."""
    sys.stdout.write(text)
    if json_path:
        print(f"wrote {write_json(json_path, payload)}")
    if markdown_path:
        markdown_path = Path(markdown_path)
        markdown_path.parent.mkdir(parents=True, exist_ok=True)
        markdown_path.write_text(text, encoding="utf-8")
        print(f"wrote {markdown_path}")


def add_output_arguments(parser, what: str = "results") -> None:
    """Add a benchmark's ``--json PATH`` and ``--markdown PATH`` (neither written by default)."""
    parser.add_argument("--json", type=Path, metavar="PATH",
                        help=f"also write the {what} as JSON here (default: not written)")
    parser.add_argument("--markdown", type=Path, metavar="PATH",
                        help="also write the markdown here (default: not written)")


def add_seed_argument(parser, default: int | None = 1, what: str = "base random seed") -> None:
    """Add a benchmark's ``--seed N`` (None: a fresh seed, printed)."""
    shown = "a fresh one, printed" if default is None else str(default)
    parser.add_argument("--seed", type=int, default=default, help=f"{what} (default {shown})")


def add_jobs_argument(parser) -> None:
    """Add a benchmark's ``--jobs N`` (worker processes; the results do not depend on it)."""
    parser.add_argument("--jobs", type=int, default=2,
                        help="worker processes (default 2; the results do not depend on it)")
