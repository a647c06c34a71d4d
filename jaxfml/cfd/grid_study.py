"""Grid convergence of what control depends on: the drag reduction of fixed actuation laws.

For each mesh and Reynolds number the developed (cached) state is run for ``t_end`` under
four laws, vmapped as one batch: no control, constant jets u = +1 and u = -1, and the
proportional lift law u_n = s u_{n-1} + (1 - s) clip(-k C_L, -1, 1) with k = 1, s = 0.5
(the PPO action smoothing). Each law is judged on the mean C_D over the last half of the
run, and its reduction against the uncontrolled run from the same state. Rows are
written as they finish (``study.json`` / ``study.md``), so an interrupted study resumes.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxfml.cfd import diagnostics
from jaxfml.cfd.batching import vmap_members
from jaxfml.cfd.config import QOI_DT, CylinderConfig
from jaxfml.cfd.developed import developed_states
from jaxfml.cfd.solver import make_interval
from jaxfml.io import atomic_write_json, atomic_write_text


class Law(NamedTuple):
    """u_n = smooth * u_{n-1} + (1 - smooth) * clip(offset - gain * C_L, -1, 1)."""

    offset: float
    gain: float
    smooth: float


LAWS = {"uncontrolled": Law(0.0, 0.0, 0.0), "jet +1": Law(1.0, 0.0, 0.0),
        "jet -1": Law(-1.0, 0.0, 0.0), "lift law": Law(0.0, 1.0, 0.5)}
"""The actuation laws of the study (``lift law``: k = 1 with the PPO smoothing)."""


def make_law_run(cfg: CylinderConfig, n: int) -> Callable:
    """Returns ``run(state, law, re) -> (cd [n], cl [n], u [n])``: ``n`` intervals under
    ``law`` (a :class:`Law` of scalars) from ``state``; vmap it over laws."""
    interval = make_interval(cfg)

    def run(state, law, re):
        def body(carry, _):
            st, u_prev, cl = carry
            target = jnp.clip(law.offset - law.gain * cl, -1.0, 1.0)
            u = law.smooth * u_prev + (1.0 - law.smooth) * target
            st, s = interval(st, u, re)
            return (st, u, s.cl), (s.cd, s.cl, u)

        zero = jnp.zeros((), jnp.float32)
        _, out = jax.lax.scan(body, (state, zero, zero), None, length=n)
        return out

    return run


def run_laws(cfg: CylinderConfig, state, laws: dict, re: float, n: int):
    """The laws ``{name: Law}`` for ``n`` intervals from one developed ``state`` (leading
    batch axis of 1), vmapped as one batch.

    Returns:
      (cd, cl, u), each [len(laws), n] numpy arrays.

    Raises:
      FloatingPointError: a run left finite values.
    """
    law = Law(*(jnp.asarray(v, jnp.float32) for v in zip(*laws.values(), strict=True)))
    batch = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (len(laws),) + x.shape[1:]),
                                   state)
    run = jax.jit(vmap_members(make_law_run(cfg, n), cfg.cells, in_axes=(0, 0, None)))
    cd, cl, u = map(np.asarray, run(batch, law, jnp.float32(re)))
    if not np.all(np.isfinite(cd)):
        raise FloatingPointError(f"non-finite drag at Re = {re:g} on {cfg.shape}")
    return cd, cl, u


def _shedding(cd: np.ndarray, cl: np.ndarray) -> dict:
    """C_L amplitude and Strouhal number of a window (crossings of C_L about its mean, so
    that a lift offset from the jets does not hide them); NaN without two whole periods."""
    try:
        st = diagnostics.shedding_stats(cd, cl - cl.mean(), QOI_DT)
    except ValueError:
        return {"cl_amp": float("nan"), "strouhal": float("nan")}
    return {"cl_amp": st.cl_amp, "strouhal": st.strouhal}


def case_row(cfg: CylinderConfig, re: float, t_end: float, cache_dir, **spin) -> dict:
    """One (mesh, Re) row: mean C_D of every law over the last half and its reduction."""
    state, _, developed = developed_states(cfg, [re], cache_dir=cache_dir, **spin)
    n = int(round(t_end / QOI_DT))
    cd, cl, u = run_laws(cfg, state, LAWS, re, n)
    half = slice(n // 2, n)
    mean_cd = cd[:, half].mean(axis=1)
    base = float(mean_cd[0])
    m = cfg.mesh()
    laws_out = {name: {"cd_mean": float(mean_cd[i]),
                       "reduction_pct": float(100 * (1 - mean_cd[i] / base)),
                       "cl_mean": float(cl[i, half].mean()),
                       "cl_rms": float(np.sqrt(np.mean(cl[i, half] ** 2))),
                       **_shedding(cd[i, half], cl[i, half]),
                       "u_mean": float(u[i, half].mean())}
                for i, name in enumerate(LAWS)}
    return {"re": float(re), "cells_per_d": cfg.cells_per_d, "stretch": cfg.stretch, "ib": cfg.ib,
            "interior_depth": cfg.ib_interior_depth if cfg.ib == "markers" else None,
            "key": cfg.key(), "grid": list(cfg.shape), "cells": cfg.cells,
            "x_range": list(cfg.x_range), "y_range": list(cfg.y_range),
            "h_min": m.h_min, "jet_cells": float(np.radians(cfg.jet_width_deg) * 0.5 / m.h_min),
            "dt": cfg.dt, "developed": bool(developed[0]), "t_end": t_end, "laws": laws_out}


def _table(rows: list[dict]) -> str:
    """The study's table; each row is compared with the finest mesh of its own Re and
    boundary. ``C_L mean, u = +1`` is the jets' static lift per unit u; its magnitude is
    the lift law's static loop gain, and where that exceeds 1 the law locks at |u| near 1
    (``lift law: mean u``). Rows made before the mean lift was recorded print ``-``."""
    finest = {}
    for r in rows:
        key = (r["re"], r["ib"])
        if key not in finest or r["h_min"] < finest[key]["h_min"]:
            finest[key] = r
    head = ["Re", "cells/D (fine)", "stretch", "boundary", "grid", "cells", "cells per jet",
            "C_D uncontrolled", "dC_D vs finest"]
    head += [f"{name} reduction" for name in list(LAWS)[1:]]
    head += ["max |d reduction| vs finest", "C_L mean, u = +1", "lift law: mean u"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        f = finest[r["re"], r["ib"]]
        base, fbase = r["laws"]["uncontrolled"]["cd_mean"], f["laws"]["uncontrolled"]["cd_mean"]
        red = [r["laws"][k]["reduction_pct"] for k in list(LAWS)[1:]]
        gap = max(abs(a - f["laws"][k]["reduction_pct"])
                  for a, k in zip(red, list(LAWS)[1:], strict=True))
        r["dcd_vs_finest_pct"] = 100 * (base / fbase - 1)
        r["max_dreduction_vs_finest"] = gap
        cells = [f"{r['re']:g}", str(r["cells_per_d"]), f"{r['stretch']:.3f}", r["ib"],
                 f"{r['grid'][0]}x{r['grid'][1]}", str(r["cells"]), f"{r['jet_cells']:.1f}",
                 f"{base:.4f}", f"{r['dcd_vs_finest_pct']:+.2f}%"]
        cl_jet = r["laws"]["jet +1"].get("cl_mean")
        cells += [f"{x:.2f}%" for x in red] + [f"{gap:.2f} pts"]
        cells += ["-" if cl_jet is None else f"{cl_jet:+.3f}",
                  f"{r['laws']['lift law']['u_mean']:+.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _case(re, cells, stretch, ib, t_end) -> tuple:
    return (round(float(re), 6), int(cells), round(float(stretch), 9), ib, round(t_end, 6))


def run_grid_study(out_dir, configs: list[CylinderConfig], reynolds, t_end: float = 100.0,
                   cache_dir="runs/cache", **spin) -> dict:
    """Runs every (config, Re) case not already in ``out_dir/study.json`` and rewrites the
    report after each; returns it. A row is done when its config key matches (so a row of
    the same mesh written by a different solver config is rerun and replaced)."""
    out = Path(out_dir)
    path = out / "study.json"
    rows = []
    if path.exists():
        rows = json.loads(path.read_text())["rows"]
    done = {(r.get("key"), round(r["re"], 6), round(r["t_end"], 6)) for r in rows}
    for re in reynolds:
        for cfg in configs:
            if (cfg.key(), round(float(re), 6), round(t_end, 6)) in done:
                continue
            case = _case(re, cfg.cells_per_d, cfg.stretch, cfg.ib, t_end)
            rows = [r for r in rows if _case(r["re"], r["cells_per_d"], r["stretch"], r["ib"],
                                             r["t_end"]) != case]
            rows.append(case_row(cfg, float(re), t_end, cache_dir, **spin))
            rows.sort(key=lambda r: (r["re"], r["stretch"] == 1.0, -r["h_min"]))
            table = _table(rows)
            laws = {k: v._asdict() for k, v in LAWS.items()}
            atomic_write_json(path, {"rows": rows, "laws": laws})
            atomic_write_text(out / "study.md", table)
    return {"rows": rows}
