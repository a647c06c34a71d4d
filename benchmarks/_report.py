"""Shared pieces of the benchmark scripts: the best-of-N timer, and the tail that prints
the summary and writes ``--json``."""

from __future__ import annotations

import time

import jax

from jaxfml.io import atomic_write_json


def best_time(fn, repeats: int) -> float:
    """Shortest wall time in seconds of ``repeats`` calls of ``fn`` (each waited for)."""
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best


def interleaved_best_times(fns: list, repeats: int) -> list[float]:
    """Shortest wall time in seconds of each of ``fns`` over ``repeats`` rounds, each round
    calling every function once in turn, so that a machine whose speed drifts (a shared
    host) weighs on every case alike and ratios between cases stay fair."""
    best = [float("inf")] * len(fns)
    for _ in range(repeats):
        for i, fn in enumerate(fns):
            t = time.perf_counter()
            jax.block_until_ready(fn())
            best[i] = min(best[i], time.perf_counter() - t)
    return best


def finish(rows: list, summary: dict, json_path: str | None, digits: int = 3) -> dict:
    """Prints ``summary`` one figure a line and writes {"rows", "summary"} to ``json_path``
    (atomically, its folder made if missing: a long benchmark never ends on a lost file)."""
    for k, v in summary.items():
        print(f"{k}: {v:.{digits}f}" if isinstance(v, float) else f"{k}: {v}")
    if json_path:
        atomic_write_json(json_path, {"rows": rows, "summary": summary})
    return summary
