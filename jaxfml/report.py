"""Tables and figures from closed-loop run folders (``jaxfml figures``).

A run folder holds one sub-folder per Reynolds number (``re300/``), each written by
:func:`jaxfml.closed_loop.run_comparison`: ``results.json`` and one ``<run>.npz`` per
controller. The report is rebuilt from those files alone, so figures can be redrawn
without rerunning any CFD.
"""

from __future__ import annotations

import json
from pathlib import Path

from jaxfml.cfd.config import ConfigError
from jaxfml.closed_loop import load_run
from jaxfml.io import atomic_write_json, atomic_write_text
from jaxfml.plotting import plot_control_runs, plot_type2, plot_vorticity_grid

COLUMNS = ("Re", "cells/D", "run", "mean C_D", "drag reduction", "C_L rms", "mean abs u",
           "saturated", "controller p50 / p99", "CFD per interval", "ratio")


def case_folder(root, re: float) -> Path:
    return Path(root) / f"re{float(re):g}"


def load_cases(root) -> list[tuple[Path, dict]]:
    """[(folder, results.json)] of every Re under ``root``, by increasing Re."""
    found = []
    for f in sorted(Path(root).glob("re*/results.json")):
        try:
            found.append((f.parent, json.loads(f.read_text())))
        except Exception as exc:
            raise ConfigError(f"cannot read {f}: {exc}") from exc
    if not found:
        raise ConfigError(f"no closed-loop results under {root} (expected re*/results.json)")
    return sorted(found, key=lambda c: c[1]["re"])


def _row(res: dict, name: str, row: dict) -> str:
    red = "-" if name == "baseline" else f"{row['drag_reduction_pct']:.1f}%"
    lat = "-" if name == "baseline" else (f"{row['controller_p50_ms']:.2f} / "
                                          f"{row['controller_p99_ms']:.2f} ms")
    ratio = "-" if name == "baseline" else f"{100 * row['latency_ratio']:.1f}%"
    cells = [f"{res['re']:g}", str(res["cfd"]["cells_per_d"]), name, f"{row['cd_mean']:.3f}",
             red, f"{row['cl_rms']:.3f}", f"{row['u_abs']:.3f}",
             f"{100 * row['u_saturated']:.0f}%", lat, f"{row['cfd_interval_ms']:.1f} ms", ratio]
    return "| " + " | ".join(cells) + " |"


def write_report(root, title: str = "Closed loop") -> Path:
    """Writes ``root/results.md``, ``root/summary.json``, per Re ``closed_loop.png`` (C_D,
    control, C_L) and ``vorticity.png`` (baseline beside controlled at t_end / 2 and t_end),
    and ``root/type2.png`` (one C_D panel per Re) when there are several Re."""
    root = Path(root)
    cases = load_cases(root)
    lines = [f"# {title}", "", "Means over the last "
             f"{cases[0][1]['runs']['baseline']['last']:g} time units of T = "
             f"{cases[0][1]['t_end']:g}.", "", "| " + " | ".join(COLUMNS) + " |",
             "|" + "---|" * len(COLUMNS)]
    panels2, summary = [], {}
    for folder, res in cases:
        runs = {n: load_run(folder / f"{n}.npz") for n in res["runs"]}
        lines += [_row(res, n, row) for n, row in res["runs"].items()]
        plot_control_runs({n: (r.t, r.cd, r.cl, r.u, n) for n, r in runs.items()},
                          folder / "closed_loop.png")
        panels = [(r.snap_x, r.snap_y, r.snap_w[i], f"{n}, Re = {res['re']:g}, t = {t:g}")
                  for i in range(len(runs["baseline"].snap_t)) for n, r in runs.items()
                  for t in [float(r.snap_t[i])]]
        if panels:
            plot_vorticity_grid(panels, folder / "vorticity.png", ncols=len(runs))
        reds = ", ".join(f"{n} C_D {-row['drag_reduction_pct']:+.1f}%"
                         for n, row in res["runs"].items() if n != "baseline")
        panels2.append((f"Re = {res['re']:g} ({res['cfd']['cells_per_d']} cells/D): {reds}",
                        runs["baseline"].t, {n: r.cd for n, r in runs.items()}))
        summary[f"{res['re']:g}"] = res["runs"]
    if len(cases) > 1:
        plot_type2(panels2, root / "type2.png")
    atomic_write_json(root / "summary.json", summary)
    return atomic_write_text(root / "results.md", "\n".join(lines) + "\n")
