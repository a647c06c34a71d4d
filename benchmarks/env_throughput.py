"""Environment steps per second: the CFD env (batch 1, 4, 8) and the surrogate env
(batch 1, 1024), each stepped as one jitted ``lax.scan`` of vmapped steps (as PPO's
rollout does) with random actions.

CFD: the ``quick`` grid at Re = 300 from the developed state (``--quick``: the tiny grid
at Re = 120); surrogate: the shipped FML-1. Compile time is reported apart; timings are
the best of ``--repeats`` runs.

    python benchmarks/env_throughput.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
from _report import best_time, finish

from jaxfml import presets
from jaxfml.control.cfd_env import cfd_env_params, make_cfd_env
from jaxfml.control.env import SurrogateParams, make_surrogate_env
from jaxfml.fml.checkpoint import load_fml


def _rollout(env, n_steps: int):
    """``run(params, key) -> sum of rewards`` over ``n_steps`` of a batch of envs (the
    batch size is that of ``key`` [B, 2])."""

    def run(params, keys):
        states = jax.vmap(env.reset, in_axes=(None, 0))(params, keys)

        def body(c, k):
            s, acc = c
            a = jax.random.uniform(k, (keys.shape[0],), minval=-1.0, maxval=1.0)
            s, r, _ = jax.vmap(env.step, in_axes=(None, 0, 0))(params, s, a)
            return (s, acc + r), None

        (_, acc), _ = jax.lax.scan(body, (states, jnp.zeros(keys.shape[0])),
                                   jax.random.split(keys[0], n_steps))
        return acc

    return jax.jit(run)


def measure(name: str, env, params, batch: int, n_steps: int, repeats: int) -> dict:
    run = _rollout(env, n_steps)
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    t = time.perf_counter()
    jax.block_until_ready(run(params, keys))
    compile_s = time.perf_counter() - t
    best = best_time(lambda: run(params, keys), repeats)
    return {"env": name, "batch": batch, "steps": n_steps, "wall_s": best,
            "env_steps_per_s": batch * n_steps / best, "compile_s": compile_s}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny CFD grid, fewer steps")
    ap.add_argument("--json", default=None, help="write rows and summary here")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--cache", default="runs/cache")
    args = ap.parse_args(argv)
    preset, re = ("tiny", 120.0) if args.quick else ("quick", 300.0)
    cfd = presets.closed_loop_cfd(preset, re)
    model, fml_params, norm, _ = load_fml(presets.assets("quick") / "fml" / "fml1_quick")
    n_m = model.config.n_m
    cfd_params = cfd_env_params(cfd, [re], cache_dir=args.cache,
                                spin_up=presets.spin_up_kwargs(preset))
    cfd_env = make_cfd_env(cfd, n_m)
    n_cfd = 20 if args.quick else 50
    rows = [measure("CFD", cfd_env, cfd_params, b, n_cfd, args.repeats) for b in (1, 4, 8)]
    sur_env = make_surrogate_env(model)
    sur_params = SurrogateParams(fml_params, norm, cfd_params.histories)
    rows += [measure("surrogate", sur_env, sur_params, b, 200, args.repeats) for b in (1, 1024)]
    print(f"{'env':>10s} {'batch':>6s} {'steps':>6s} {'wall':>8s} {'env steps/s':>12s} "
          f"{'compile':>8s}")
    for r in rows:
        print(f"{r['env']:>10s} {r['batch']:6d} {r['steps']:6d} {r['wall_s']:7.2f}s "
              f"{r['env_steps_per_s']:12.1f} {r['compile_s']:7.1f}s")
    pick = {(r["env"], r["batch"]): r["env_steps_per_s"] for r in rows}
    summary = {"cfd_env_steps_per_s": max(v for (e, _), v in pick.items() if e == "CFD"),
               "cfd_env_steps_per_s_batch1": pick[("CFD", 1)],
               "cfd_env_steps_per_s_batch8": pick[("CFD", 8)],
               "surrogate_env_steps_per_s": pick[("surrogate", 1024)],
               "surrogate_env_steps_per_s_batch1": pick[("surrogate", 1)],
               "surrogate_over_cfd": pick[("surrogate", 1024)]
               / max(v for (e, _), v in pick.items() if e == "CFD"),
               "cfd_grid": f"{cfd.shape[0]}x{cfd.shape[1]}, {cfd.cells_per_d} cells/D, "
                           f"{cfd.substeps} solver steps per env step",
               "device": jax.devices()[0].device_kind}
    return finish(rows, summary, args.json)


if __name__ == "__main__":
    main()
