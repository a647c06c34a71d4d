"""Shared tail of the benchmark scripts: print the summary, write ``--json``."""

from __future__ import annotations

import json


def finish(rows: list, summary: dict, json_path: str | None, digits: int = 3) -> dict:
    """Prints ``summary`` one figure a line and writes {"rows", "summary"} to ``json_path``."""
    for k, v in summary.items():
        print(f"{k}: {v:.{digits}f}" if isinstance(v, float) else f"{k}: {v}")
    if json_path:
        with open(json_path, "w") as f:
            json.dump({"rows": rows, "summary": summary}, f, indent=2)
    return summary
