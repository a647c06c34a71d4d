"""CFD throughput on a CPU: one process on every core, one pinned to a single core, one per
core side by side (what ``jaxfml control --workers`` and ``reproduce`` do), and one vmapped
batch over every core.

Each case runs in fresh processes (XLA sizes its thread pool when it starts, so a pin must
come before JAX does): ms per 0.1 time units of one run on the ``quick`` mesh at the
preset's lowest Re (100; a batch spans its Re range) (``--quick``: the ``tiny`` mesh,
fewer intervals), the best of ``--repeats`` calls after
compilation, and the runs x intervals per wall second that the case delivers in all.

    python benchmarks/cfd_workers.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys


def child(preset: str, batch: int, intervals: int, repeats: int, core: int | None) -> None:
    """One timed process: prints {"ms_per_interval"} (per run) as its last line."""
    if core is not None:
        os.sched_setaffinity(0, {core})
    import time

    import jax
    import jax.numpy as jnp

    from jaxfml import presets
    from jaxfml.cfd import initial_state, make_trajectory

    cfg = presets.cfd_config(preset)
    state = initial_state(cfg, perturb=0.3)
    controls, re = jnp.zeros((intervals,), jnp.float32), jnp.float32(cfg.re_min)
    traj = jax.jit(make_trajectory(cfg))
    if batch > 1:
        traj = jax.jit(jax.vmap(make_trajectory(cfg)))
        state = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)), state)
        controls = jnp.zeros((batch, intervals), jnp.float32)
        re = jnp.linspace(cfg.re_min, cfg.re_max, batch).astype(jnp.float32)
    jax.block_until_ready(traj(state, controls, re))
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(traj(state, controls, re))
        best = min(best, time.perf_counter() - t)
    print(json.dumps({"ms_per_interval": 1e3 * best / intervals / batch,
                      "cells": cfg.cells}))


def run_case(name: str, procs: list[tuple[int, int | None]], args) -> dict:
    """Starts one process per (batch, core) of ``procs`` at once and waits for all."""
    base = [sys.executable, __file__, "--child", "--preset", args.preset, "--intervals",
            str(args.intervals), "--repeats", str(args.repeats)]
    running = [subprocess.Popen([*base, "--batch", str(b),
                                 *([] if c is None else ["--core", str(c)])],
                                stdout=subprocess.PIPE, text=True) for b, c in procs]
    outs = [json.loads(p.communicate()[0].strip().splitlines()[-1]) for p in running]
    if any(p.returncode for p in running):
        raise SystemExit(f"case {name}: a child process failed")
    ms = [o["ms_per_interval"] for o in outs]
    runs = sum(b for b, _ in procs)
    # Runs x intervals per second: each process advances its batch at its own pace.
    rate = sum(b * 1e3 / m for (b, _), m in zip(procs, ms, strict=True))
    return {"case": name, "processes": len(procs), "runs": runs, "cells": outs[0]["cells"],
            "ms_per_interval": max(ms), "run_intervals_per_s": rate}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny mesh, fewer intervals")
    ap.add_argument("--json", default=None, help="write rows and summary here")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--preset", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--intervals", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--batch", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--core", type=int, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.preset, args.batch, args.intervals, args.repeats, args.core)
        return
    from _report import finish  # imports JAX: not before a child has pinned itself

    args.preset = args.preset or ("tiny" if args.quick else "quick")
    args.intervals = args.intervals or (20 if args.quick else 100)
    cores = sorted(os.sched_getaffinity(0))
    n = len(cores)
    rows = [run_case("one process, every core", [(1, None)], args),
            run_case("one process, one pinned core", [(1, cores[0])], args),
            run_case(f"{n} processes, one pinned core each", [(1, c) for c in cores], args),
            run_case(f"one process, every core, vmapped batch of {n}", [(n, None)], args)]
    print(f"{'case':<48} {'cells':>7} {'ms / 0.1 per run':>17} {'run-intervals / s':>18}")
    for r in rows:
        print(f"{r['case']:<48} {r['cells']:>7} {r['ms_per_interval']:>17.2f} "
              f"{r['run_intervals_per_s']:>18.1f}")
    one = rows[0]["run_intervals_per_s"]
    finish(rows, {"cores": n, "ms_unpinned": rows[0]["ms_per_interval"],
                  "ms_pinned": rows[1]["ms_per_interval"],
                  "workers_over_one_process": rows[2]["run_intervals_per_s"] / one,
                  "batch_over_one_process": rows[3]["run_intervals_per_s"] / one}, args.json)


if __name__ == "__main__":
    main()
