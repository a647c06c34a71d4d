"""PPO training throughput on the FML-1 surrogate (samples = environment steps).

The whole run (rollouts of 200 steps over vmapped envs, GAE, 4 epochs of minibatch
updates) is one jitted call; it is compiled and run once, then timed on a second run with
a new key. FML weights are a fresh initialisation of the paper's FML-1 size.

    python benchmarks/ppo_throughput.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from _report import finish

from jaxfml.control.env import SurrogateParams, make_surrogate_env
from jaxfml.control.ppo import PPOConfig, make_train, observation_scaling
from jaxfml.fml.model import FML1, Normalizer, make_model


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="100 episodes instead of 1000")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    episodes = 100 if args.quick else 1000
    model = make_model(FML1)
    norm = Normalizer(jnp.asarray([1.42, 0.0]), jnp.asarray([0.07, 0.7]), jnp.float32(0.0),
                      jnp.float32(0.58), jnp.asarray([0.02, 0.4]))
    t = 0.1 * np.arange(200)
    hist = np.stack([1.42 + 0.05 * np.sin(2.7 * t), 0.7 * np.sin(1.35 * t)], -1)[None]
    p = SurrogateParams(model.init(jax.random.PRNGKey(0)), norm, jnp.asarray(hist, jnp.float32))
    cfg = PPOConfig(episodes=episodes, j_ref=1.42, j_scale=0.07)
    train, _ = make_train(make_surrogate_env(model), cfg, *observation_scaling(norm, FML1.n_m))
    train = jax.jit(train)
    t0 = time.perf_counter()
    jax.block_until_ready(train(jax.random.PRNGKey(1), p))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(train(jax.random.PRNGKey(2), p))
    wall = time.perf_counter() - t0
    samples = episodes * 200
    summary = {"samples_per_s": samples / wall, "samples": samples, "wall_s": wall,
               "compile_plus_first_run_s": first,
               "seconds_for_1e6_samples": 1e6 / (samples / wall),
               "n_envs": cfg.n_envs, "device": jax.devices()[0].device_kind}
    print(f"{'episodes':>8s} {'samples':>9s} {'wall s':>8s} {'samples/s':>10s}")
    print(f"{episodes:8d} {samples:9d} {wall:8.2f} {samples / wall:10.0f}")
    return finish([summary], summary, args.json, digits=2)


if __name__ == "__main__":
    main()
