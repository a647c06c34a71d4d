"""Tables and figures from closed-loop run folders (``jaxfml figures``).

A run folder holds one sub-folder per Reynolds number (``re300/``), each written by
:func:`jaxfml.closed_loop.run_comparison`: ``results.json`` and one ``<run>.npz`` per
controller. The report is rebuilt from those files alone, so figures can be redrawn
without rerunning any CFD.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from jaxfml.cfd.config import QOI_DT
from jaxfml.closed_loop import load_run
from jaxfml.control.evaluate import ANCHOR_T
from jaxfml.errors import RunFileError
from jaxfml.io import atomic_write_json, atomic_write_text
from jaxfml.plotting import plot_control_runs, plot_predictions, plot_type2, plot_vorticity_grid

COLUMNS = ("Re", "cells/D", "start", "run", "mean C_D", "drag reduction", "vs best baseline",
           "surrogate predicted", "surrogate re-anchored", "C_L rms", "mean abs u", "saturated",
           "FML error C_D / C_L (T = 2)", "controller p50 / p99", "CFD per interval", "ratio")
ORDER = ("baseline", "constant", "lift_p", "lift_pd", "ppo", "ppo_residual", "mpc", "gain_mpc")
HORIZON = 20
"""Steps of the surrogate-error windows (T = 2, the paper's MPC horizon and FML-2's check)."""


def case_folder(root, re: float, phase: float = 0.0) -> Path:
    """``re300`` for the developed state itself, ``re300_phase1.2`` for a start 1.2 time
    units of uncontrolled flow later."""
    return Path(root) / (f"re{float(re):g}" + (f"_phase{float(phase):g}" if phase else ""))


def load_cases(root) -> list[tuple[Path, dict]]:
    """[(folder, results.json)] of every Re and start phase under ``root``, by increasing
    Re, then phase."""
    found = []
    for f in sorted(Path(root).glob("re*/results.json")):
        try:
            found.append((f.parent, json.loads(f.read_text())))
        except Exception as exc:
            raise RunFileError(f"cannot read {f}: {exc}") from exc
    if not found:
        raise RunFileError(f"no closed-loop results under {root} (expected re*/results.json)")
    return sorted(found, key=lambda c: (c[1]["re"], c[1].get("phase", 0.0)))


def scored_samples(res: dict) -> int:
    """Samples of a closed-loop case's scored window (its last ``last`` time units)."""
    return int(round(res["runs"]["baseline"]["last"] / QOI_DT))


def surrogate_errors(res: dict, runs: dict, horizon: int = HORIZON,
                     surrogate: tuple | None = None, detail: bool = False) -> dict:
    """Error of the run's FML model along each run over its last ``last`` time units (windows
    of ``horizon`` steps, T = 2 by default, started every 1.0), against the recorded CFD; {}
    when the model cannot be loaded or no window fits.

    Args:
      surrogate: (model, params, norm) to score instead of loading ``res["fml_dir"]``
        (a caller scoring one model over many cases loads it once).
      detail: add the C_D error's breakdown of
        :func:`jaxfml.fml.validate.windowed_errors`.
    """
    from jaxfml.fml.checkpoint import CheckpointError, load_surrogate
    from jaxfml.fml.validate import windowed_errors

    if surrogate is None:
        try:
            surrogate = load_surrogate(res["fml_dir"])[:3]
        except (KeyError, CheckpointError):
            return {}
    model, params, norm = surrogate
    base = runs["baseline"]
    k = scored_samples(res)
    amp = 0.5 * float(base.cl[-k:].max() - base.cl[-k:].min())
    n = len(base.cd)
    starts = np.arange(max(n - k, model.config.n_m), n - horizon - 1, 10)
    if starts.size == 0:
        return {}
    return {name: windowed_errors(model, params, norm, np.stack([r.cd, r.cl], -1), r.u[1:],
                                  horizon, starts, max(amp, 1e-6), detail)
            for name, r in runs.items()}


def case_margins(res: dict) -> dict:
    """The best classical run of one Re on the CFD and each learned run's margin over it
    (:func:`jaxfml.control.evaluate.margins` on the CFD reductions)."""
    from jaxfml.control.evaluate import margins

    return margins({n: {"reduction_pct": r.get("drag_reduction_pct")}
                    for n, r in res["runs"].items()})


def _row(res: dict, name: str, row: dict, err: dict | None, marg: dict) -> str:
    red = "-" if name == "baseline" else f"{row['drag_reduction_pct']:.1f}%"
    vs = (f"{marg[name + '_margin_pts']:+.1f} pts" if f"{name}_margin_pts" in marg else
          "best" if marg.get("baseline_best") == name else "-")
    pred = None if name == "baseline" else res.get("surrogate_reduction_pct", {}).get(name)
    pred = "-" if pred is None else f"{pred:.1f}%"
    anch = None if name == "baseline" else res.get("anchored_reduction_pct", {}).get(name)
    anch = "-" if anch is None else f"{anch:.1f}%"
    lat = "-" if name == "baseline" else (f"{row['controller_p50_ms']:.2f} / "
                                          f"{row['controller_p99_ms']:.2f} ms")
    ratio = "-" if name == "baseline" else f"{100 * row['latency_ratio']:.1f}%"
    if row.get("offline"):  # a reference that runs the CFD inside each decision
        lat = f"offline: {row['decision_s']:.1f} s a decision" if "decision_s" in row \
            else "offline"
        ratio = "-"
    cells = [f"{res['re']:g}", str(res["cfd"]["cells_per_d"]), f"+{res.get('phase', 0.0):g}",
             name, f"{row['cd_mean']:.3f}",
             red, vs, pred, anch, f"{row['cl_rms']:.3f}", f"{row['u_abs']:.3f}",
             f"{100 * row['u_saturated']:.0f}%",
             "-" if not err else (f"{100 * err['cd_rel_l2']:.2f}% / "
                                  f"{100 * err['cl_rms_over_amp']:.1f}%"),
             lat, f"{row['cfd_interval_ms']:.1f} ms", ratio]
    return "| " + " | ".join(cells) + " |"


def write_report(root, title: str = "Closed loop") -> Path:
    """Writes ``root/results.md``, ``root/summary.json``, per Re ``closed_loop.png`` (C_D,
    control, C_L) and ``vorticity.png`` (baseline beside controlled at t_end / 2 and t_end),
    ``root/type2.png`` (one C_D panel per Re) when there are several Re, and
    ``root/predictions.png`` (the surrogate's predictions against the CFD) when the runs
    have re-anchored predictions. The figures and
    summary.json show each Re's earliest start phase (``start_phase`` in the summary); the
    tables every start. The FML error
    column is the run's own surrogate predicting each recorded run (:func:`surrogate_errors`)."""
    root = Path(root)
    cases = load_cases(root)
    lines = [f"# {title}", "", "Means over the last "
             f"{cases[0][1]['runs']['baseline']['last']:g} time units of T = "
             f"{cases[0][1]['t_end']:g}. \"vs best baseline\": a learned controller's drag "
             "reduction minus the best classical controller's (constant blowing or lift "
             "feedback, settings from their surrogate sweep) on the same run. \"surrogate "
             "predicted\": the reduction the controller gets on its own surrogate, scored like "
             "the CFD run (as long, over the same closing window) from four starts in the "
             "same developed history. \"surrogate re-anchored\": the same, but restarted "
             "from the CFD run's own state (its recorded history) at the start of every "
             f"{cases[0][1].get('anchored_window_t', ANCHOR_T):g} time units of the closing "
             "window and run to the next, against zero control restarted alike along the "
             "uncontrolled run.",
             "",
             "| " + " | ".join(COLUMNS) + " |",
             "|" + "---|" * len(COLUMNS)]
    panels2, summary, by_phase, points = [], {}, {}, []
    # Figures and summary.json describe each Re's earliest start (the developed state when
    # it was run; cases come sorted by Re, then phase).
    earliest = {}
    for _, res in cases:
        earliest.setdefault(res["re"], res.get("phase", 0.0))
    for folder, res in cases:
        names = sorted(res["runs"], key=lambda n: (ORDER.index(n) if n in ORDER else 9, n))
        res = {**res, "runs": {n: res["runs"][n] for n in names}}
        runs = {n: load_run(folder / f"{n}.npz") for n in names}
        errs = surrogate_errors(res, runs)
        marg = case_margins(res)
        lines += [_row(res, n, row, errs.get(n), marg) for n, row in res["runs"].items()]
        for n, row in res["runs"].items():
            if n != "baseline":
                by_phase.setdefault((res["re"], n), []).append(
                    (row["drag_reduction_pct"], marg.get(f"{n}_margin_pts")))
                points.append((n, res["re"], row["drag_reduction_pct"],
                               res.get("surrogate_reduction_pct", {}).get(n),
                               res.get("anchored_reduction_pct", {}).get(n)))
        phase = res.get("phase", 0.0)
        if phase != earliest[res["re"]]:
            continue
        plot_control_runs({n: (r.t, r.cd, r.cl, r.u, n) for n, r in runs.items()},
                          folder / "closed_loop.png")
        panels = [(r.snap_x, r.snap_y, r.snap_w[i], f"{n}, Re = {res['re']:g}, t = {t:g}")
                  for i in range(len(runs["baseline"].snap_t)) for n, r in runs.items()
                  for t in [float(r.snap_t[i])]]
        if panels:
            plot_vorticity_grid(panels, folder / "vorticity.png", ncols=len(runs))
        reds = [f"{n} {-row['drag_reduction_pct']:+.1f}%"
                for n, row in res["runs"].items() if n != "baseline"]
        # Three runs a line, so that six or seven fit over a panel of the Type-II figure.
        title = [", ".join(reds[i:i + 3]) for i in range(0, len(reds), 3)]
        panels2.append((f"Re = {res['re']:g} ({res['cfd']['cells_per_d']} cells/D), C_D change:\n"
                        + "\n".join(title),
                        runs["baseline"].t, {n: r.cd for n, r in runs.items()}))
        surr = res.get("surrogate_reduction_pct", {})
        anch = res.get("anchored_reduction_pct", {})
        summary[f"{res['re']:g}"] = {
            **{n: {**row, **({"fml_error": errs[n]} if n in errs else {}),
                   **({"surrogate_reduction_pct": surr[n]} if n in surr else {}),
                   **({"anchored_reduction_pct": anch[n]} if n in anch else {})}
               for n, row in res["runs"].items()}, "margins": marg, "start_phase": phase}
    if len(panels2) > 1:
        plot_type2(panels2, root / "type2.png")
    if any(p[4] is not None for p in points):
        plot_predictions(points, root / "predictions.png")
    atomic_write_json(root / "summary.json", summary)
    if any(len(v) > 1 for v in by_phase.values()):
        lines += _phase_table(by_phase)
        atomic_write_json(root / "phases.json", [
            {"re": re, "run": n, **phase_stats(v)} for (re, n), v in by_phase.items()])
    return atomic_write_text(root / "results.md", "\n".join(lines) + "\n")


def phase_stats(values: list) -> dict:
    """Mean, min and max over start phases of [(reduction %, margin pts or None)]."""
    red = np.asarray([v[0] for v in values], float)
    out = {"phases": len(values), "reduction_mean": float(red.mean()),
           "reduction_min": float(red.min()), "reduction_max": float(red.max())}
    if all(v[1] is not None for v in values):
        m = np.asarray([v[1] for v in values], float)
        out.update(margin_mean=float(m.mean()), margin_min=float(m.min()),
                   margin_max=float(m.max()))
    return out


def _phase_table(by_phase: dict) -> list[str]:
    """Mean and range of the drag reduction (and margin) over the start phases."""
    lines = ["", "Over the start phases (each start has its own uncontrolled baseline):", "",
             "| Re | run | starts | drag reduction: mean (min to max) | "
             "vs best baseline: mean (min to max) |", "|---|---|---|---|---|"]
    for (re, n), v in by_phase.items():
        st = phase_stats(v)
        marg = ("-" if "margin_mean" not in st else
                f"{st['margin_mean']:+.1f} ({st['margin_min']:+.1f} to "
                f"{st['margin_max']:+.1f}) pts")
        lines.append(f"| {re:g} | {n} | {st['phases']} | {st['reduction_mean']:.1f}% "
                     f"({st['reduction_min']:.1f} to {st['reduction_max']:.1f}) | {marg} |")
    return lines
