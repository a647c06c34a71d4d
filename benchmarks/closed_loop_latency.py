"""Controller latency measured inside the closed loop, beside the CFD interval it answers.

The shipped refined FML-1 and its PPO policy drive the CFD at Re = 300
(``run_closed_loop``) with the preset's controllers: PPO, the shipped residual PPO
policy, MPC (the preset's form; the residual MPC corrects the PD law of the shipped
baseline sweep) and the gain-selecting MPC. Each controller call and each 0.1 CFD
interval is timed where it happens in the loop, after both are compiled, from the cached
developed state (spun up first if missing).
Full: the ``quick`` preset's mesh (26 fine cells/D) and the default mesh (52 fine cells/D,
the ``paper`` preset's); ``--quick``: the tiny test grid at Re = 120.

    python benchmarks/closed_loop_latency.py [--quick] [--json PATH] [--intervals N]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
from _report import finish

from jaxfml import presets
from jaxfml.closed_loop import run_closed_loop
from jaxfml.control.baselines import read_settings
from jaxfml.control.controllers import make_set
from jaxfml.control.train_ppo import load_policy
from jaxfml.fml.checkpoint import load_fml
from jaxfml.io import read_tagged_json

CONTROLLERS = ("ppo", "ppo_residual", "mpc", "gain_mpc")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny grid, 30 intervals")
    ap.add_argument("--json", default=None)
    ap.add_argument("--intervals", type=int, default=None)
    ap.add_argument("--cache", default="runs/cache")
    args = ap.parse_args(argv)
    n = args.intervals or (30 if args.quick else 300)
    assets = presets.assets("quick")
    _, refined = read_tagged_json(assets / "manifest.json", "jaxfml.assets.v1",
                                  lambda m: m["refined"]["fml1"], SystemExit)
    model, params, norm, _ = load_fml(assets / refined["fml_dir"])
    n_m = model.config.n_m
    policy, pparams, pinfo = load_policy(assets / refined["ppo_dir"], n_m=n_m)
    rpolicy, rparams, rinfo = load_policy(assets / refined["ppo_residual_dir"], n_m=n_m)
    settings = read_settings(assets / refined.get("baselines", f"{refined['ppo_dir']}/"
                                                  "surrogate_eval.json"))
    if args.quick:
        cases = [("tiny", presets.type1_reynolds("tiny"), presets.cfd_config("tiny"))]
    else:
        cases = [("quick", 300.0, presets.cfd_config("quick")),
                 ("quick", 300.0, presets.DEFAULT_GRID)]
    rows = []
    for preset, re, cfd in cases:
        ctrls = make_set(CONTROLLERS, model=model, fml=(params, norm),
                         mpc_cfg=presets.mpc_config(preset),
                         policy=(policy, pparams, pinfo["n_m"]), baseline_settings=settings,
                         residual_policy=(rpolicy, rparams, rinfo["n_m"]))
        for name, (ctrl, plan0, cp) in ctrls.items():
            name = name.upper()
            tic = time.perf_counter()
            res = run_closed_loop(cfd, re, ctrl, cp, n_m, t_end=0.1 * n, plan0=plan0,
                                  cache_dir=args.cache, progress=False,
                                  spin_up=presets.spin_up_kwargs(preset))
            wall = time.perf_counter() - tic
            p50 = float(np.median(res.controller_ms))
            cfd_ms = float(np.median(res.cfd_ms))
            rows.append({"grid": f"{cfd.cells_per_d} cells/D {cfd.shape[0]}x{cfd.shape[1]}",
                         "controller": name, "controller_p50_ms": p50,
                         "controller_p99_ms": float(np.percentile(res.controller_ms, 99)),
                         "cfd_interval_ms": cfd_ms, "ratio": p50 / cfd_ms,
                         "loop_ms_per_interval": float(np.mean(res.cfd_ms
                                                               + res.controller_ms)),
                         "wall_s_with_setup": wall})
    print(f"{'grid':24s} {'ctrl':>8s} {'p50 ms':>8s} {'p99 ms':>8s} {'CFD ms':>8s} "
          f"{'ratio':>7s}")
    for r in rows:
        print(f"{r['grid']:24s} {r['controller']:>8s} {r['controller_p50_ms']:8.3f} "
              f"{r['controller_p99_ms']:8.3f} {r['cfd_interval_ms']:8.2f} "
              f"{100 * r['ratio']:6.2f}%")
    summary = {f"{r['controller'].lower()}_over_cfd_{r['grid'].split()[0]}cpd": r["ratio"]
               for r in rows}
    summary.update({"intervals": n, "device": jax.devices()[0].device_kind})
    return finish(rows, summary, args.json, digits=4)


if __name__ == "__main__":
    main()
