"""FML training and rollout speed for the paper's two model sizes.

Prints training steps/s (batch 4096, n_R = 3, Adam, one jitted scan of steps) and the
latency of a jitted 20-step rollout (compilation excluded, best of many calls).

    python benchmarks/fml_train.py [--quick] [--json PATH] [--model NAME=N_M:W,W,...]

``--model`` (repeatable) times another memory and width beside the paper's two, e.g.
``--model fml1_m50=50:100,100,100,100``.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from _report import finish

from jaxfml.fml.model import FML1, FML2, FMLConfig, Normalizer, make_model
from jaxfml.fml.rollout import make_rollout
from jaxfml.fml.train import Segments, TrainConfig, make_trainer


def train_speed(cfg, batch: int, steps: int, repeats: int) -> dict:
    model = make_model(cfg)
    tc = TrainConfig(steps=steps, batch=batch, steps_per_call=steps)
    n_l = cfg.n_m + 1 + tc.n_r
    rng = np.random.default_rng(0)
    pool = Segments(jnp.asarray(rng.normal(size=(20_000, n_l, 2)), jnp.float32),
                    jnp.asarray(rng.uniform(-1, 1, size=(20_000, n_l - 1)), jnp.float32))
    norm = Normalizer.fit(rng.normal(size=(2, 10, 2)), rng.uniform(-1, 1, size=(2, 9)))
    init, run, _ = make_trainer(model, tc)
    state = init(jax.random.PRNGKey(1), model.init(jax.random.PRNGKey(0)))
    t = time.perf_counter()
    state, losses = run(state, norm, pool)
    jax.block_until_ready(losses)
    compile_s = time.perf_counter() - t
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        state, losses = run(state, norm, pool)
        jax.block_until_ready(losses)
        best = min(best, time.perf_counter() - t)
    return {"model": f"n_M={cfg.n_m} {cfg.layers}", "batch": batch,
            "train_steps_per_s": steps / best, "compile_s": compile_s}


def rollout_latency(cfg, horizon: int, calls: int) -> float:
    model = make_model(cfg)
    params = model.init(jax.random.PRNGKey(0))
    norm = Normalizer.fit(np.ones((1, 3, 2)) + np.arange(6).reshape(1, 3, 2), np.ones((1, 2)))
    roll = jax.jit(make_rollout(model))
    args = (params, norm, jnp.ones((cfg.n_m + 1, 2)), jnp.zeros(cfg.n_m), jnp.zeros(horizon))
    jax.block_until_ready(roll(*args))
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        jax.block_until_ready(roll(*args))
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def parse_model(text: str) -> tuple[str, FMLConfig]:
    """``NAME=N_M:W,W,...`` as (NAME, the FML config of that memory and those widths)."""
    name, _, spec = text.partition("=")
    n_m, _, widths = spec.partition(":")
    try:
        return name, FMLConfig(n_m=int(n_m), hidden=tuple(int(w) for w in widths.split(",")))
    except ValueError as exc:
        raise SystemExit(f"--model expects NAME=N_M:W,W,..., got {text!r}") from exc


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer timed steps")
    ap.add_argument("--json", default=None)
    ap.add_argument("--model", action="append", default=[], metavar="NAME=N_M:W,W,...",
                    help="another model to time beside the paper's two (repeatable)")
    args = ap.parse_args(argv)
    steps, repeats, calls = (20, 2, 200) if args.quick else (100, 3, 2000)
    rows = []
    for name, cfg in (("fml1", FML1), ("fml2", FML2), *map(parse_model, args.model)):
        row = train_speed(cfg, 4096, steps, repeats)
        row["rollout20_ms"] = rollout_latency(cfg, 20, calls)
        row["name"] = name
        rows.append(row)
    print(f"{'model':14s} {'layers':32s} {'batch':>5s} {'steps/s':>8s} {'compile':>8s} "
          f"{'rollout20 ms':>12s}")
    for r in rows:
        print(f"{r['name']:14s} {r['model']:32s} {r['batch']:5d} {r['train_steps_per_s']:8.1f} "
              f"{r['compile_s']:7.1f}s {r['rollout20_ms']:12.3f}")
    summary = {"fml1_train_steps_per_s": rows[0]["train_steps_per_s"],
               "fml2_train_steps_per_s": rows[1]["train_steps_per_s"],
               "rollout20_ms": rows[1]["rollout20_ms"],
               "paper_100k_steps_fml2_hours": 1e5 / rows[1]["train_steps_per_s"] / 3600,
               "device": jax.devices()[0].device_kind,
               **{f"{r['name']}_train_steps_per_s": r["train_steps_per_s"] for r in rows[2:]}}
    return finish(rows, summary, args.json)


if __name__ == "__main__":
    main()
