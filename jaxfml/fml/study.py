"""Open-loop error against data size: the study that fixes N_sim and T_sim.

Trains G on prefixes of one data set (the first N trajectories, the first T time units of
each) and runs the open-loop validation of each model on the same fresh CFD runs.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from jaxfml.cfd.config import QOI_DT
from jaxfml.data.dataset import Dataset
from jaxfml.fml.fit import fit
from jaxfml.fml.model import FMLConfig
from jaxfml.fml.train import TrainConfig
from jaxfml.fml.validate import validate
from jaxfml.io import atomic_write_json, atomic_write_text


def prefix(data: Dataset, n_sim: int, t_sim: float) -> Dataset:
    """The first ``n_sim`` trajectories, cut to their first ``t_sim`` time units."""
    n_step = int(round(t_sim / QOI_DT))
    if n_sim > len(data.re) or n_step > data.u.shape[1]:
        raise ValueError(f"data set has {len(data.re)} x {data.u.shape[1] * QOI_DT:g}, "
                         f"asked for {n_sim} x {t_sim:g}")
    cfg = dataclasses.replace(data.config, n_sim=n_sim, t_sim=t_sim)
    return Dataset(data.V[:n_sim, :n_step + 1], data.u[:n_sim, :n_step], data.re[:n_sim],
                   data.index[:n_sim], cfg)


def data_size_study(data: Dataset, model_cfg: FMLConfig, train_cfg: TrainConfig,
                    model_name: str, sizes, t_sims, out_dir, cases, cache_dir,
                    n_traj: int = 4) -> list[dict]:
    out = Path(out_dir)
    rows = []
    for n in sizes:
        for t in t_sims:
            sub = prefix(data, n, t)
            run = out / f"n{n}_t{t:g}"
            summary = fit(sub, model_cfg, train_cfg, run)
            rep = validate(run, data.config, model_name, run, n_traj=n_traj,
                           cache_dir=cache_dir, cases=cases)
            worst = lambda k, rep=rep: max(r[k] for r in rep["rows"])
            rows.append({"n_sim": n, "t_sim": t, "n_train": summary["n_train"],
                         "val_loss": summary["final_val_loss"],
                         "cd_rel_l2": worst("cd_rel_l2_mean"),
                         "cl_rms_over_amp": worst("cl_rms_over_amp_mean"),
                         "cl_max_over_amp": worst("cl_max_over_amp_mean")})
            _write(out, model_name, rows)
    return rows


def _write(out: Path, model_name: str, rows) -> None:
    atomic_write_json(out / f"study_{model_name}.json", {"rows": rows})
    lines = ["| N_sim | T_sim | trained on | val loss | C_D rel. L2 | C_L rms / amp | "
             "C_L max / amp |", "|" + "---|" * 7]
    lines += [f"| {r['n_sim']} | {r['t_sim']:g} | {r['n_train']} | {r['val_loss']:.2e} | "
              f"{100 * r['cd_rel_l2']:.2f}% | {100 * r['cl_rms_over_amp']:.1f}% | "
              f"{100 * r['cl_max_over_amp']:.1f}% |" for r in rows]
    atomic_write_text(out / f"study_{model_name}.md", "\n".join(lines) + "\n")
