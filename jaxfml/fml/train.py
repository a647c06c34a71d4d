"""Training of G with the multi-step loss (paper eqs. 4.6-4.7).

Segments of length n_L = n_M + 1 + n_R start at n0 ~ U{0..N_step - n_L}, n_B per
trajectory, drawn once into a pool. One optimizer step draws a batch from the pool, marches
G n_R times from the segment's first n_M + 1 values (the true controls throughout) and
minimises (1/n_R) sum_k ||(V_{n0+n_M+k} - V~_{n_M+k}) / s_V||^2, the squared error in
units of the data's standard deviation s_V. Adam with lr 5e-4 decaying by 0.9999 per step.
``steps_per_call`` steps run as one jitted ``lax.scan``; no host round trip per step.

Beyond the paper, ``input_noise`` > 0 adds Gaussian noise of that many s_V to the n_M + 1
input values V of every training segment (fresh each step; the targets and the validation
loss stay clean), so G learns to pull a perturbed history back towards the data rather
than to carry its error on: the noise-injection remedy for the drift of long
autoregressive rollouts (Sanchez-Gonzalez et al., "Learning to simulate complex physics
with graph networks", ICML 2020, section 3).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxfml.errors import ConfigError
from jaxfml.fml.model import FMLConfig, Model, Normalizer
from jaxfml.fml.rollout import make_rollout


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (paper section 5.2).

    Attributes:
      steps: optimizer steps (the paper's "epochs": 100,000).
      batch: segments per step (4096).
      n_r: recurrent steps in the loss (3).
      n_b: segments drawn per trajectory into the pool.
      lr, decay: exponential schedule lr * decay**step.
      val_fraction: trajectories held out for validation.
      steps_per_call: steps fused into one jitted call.
      seed: initialisation, pool and batch sampling seed.
      input_noise: standard deviation, in units of s_V, of the Gaussian noise on the
        input values of a training segment (0: the paper's clean inputs).
    """

    steps: int = 100_000
    batch: int = 4096
    n_r: int = 3
    n_b: int = 200
    lr: float = 5e-4
    decay: float = 0.9999
    val_fraction: float = 0.1
    steps_per_call: int = 500
    seed: int = 0
    input_noise: float = 0.0

    def __post_init__(self):
        if min(self.steps, self.batch, self.n_r, self.n_b, self.steps_per_call) < 1:
            raise ConfigError("steps, batch, n_r, n_b and steps_per_call must be >= 1")
        if not (0 < self.lr) or not (0 < self.decay <= 1):
            raise ConfigError("need lr > 0 and 0 < decay <= 1")
        if not (np.isfinite(self.input_noise) and 0 <= self.input_noise <= 1):
            raise ConfigError(f"input_noise must be in [0, 1] (units of s_V), got "
                              f"{self.input_noise}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class Segments(NamedTuple):
    """v: [S, n_L, 2]; u: [S, n_L - 1]."""

    v: jnp.ndarray
    u: jnp.ndarray


class TrainState(NamedTuple):
    params: dict
    opt_state: tuple
    step: jnp.ndarray
    key: jnp.ndarray


def sample_starts(key, n_traj: int, n_step: int, n_l: int, n_b: int) -> jnp.ndarray:
    """[n_traj, n_b] start indices n0 ~ U{0..n_step - n_l}."""
    if n_step < n_l:
        raise ConfigError(f"trajectories of {n_step} steps are shorter than a segment "
                          f"({n_l} = n_M + 1 + n_R)")
    return jax.random.randint(key, (n_traj, n_b), 0, n_step - n_l + 1)


def make_segments(V, u, starts, n_l: int) -> Segments:
    """Cuts segments V[n0 : n0 + n_L], u[n0 : n0 + n_L - 1] for every start.

    Args:
      V: [N, N_step + 1, 2]; u: [N, N_step]; starts: [N, n_B].
    """
    V, u = jnp.asarray(V), jnp.asarray(u)
    offs = jnp.arange(n_l)
    idx = starts[..., None] + offs[None, None, :]  # [N, n_B, n_L]
    traj = jnp.arange(V.shape[0])[:, None, None]
    v_seg = V[traj, idx]  # [N, n_B, n_L, 2]
    u_seg = u[traj, idx[..., :-1]]
    return Segments(v_seg.reshape(-1, n_l, 2), u_seg.reshape(-1, n_l - 1))


def multistep_loss(model: Model, n_r: int, input_noise: float = 0.0) -> Callable:
    """Returns ``loss(params, norm, seg, key=None) -> scalar`` (eq. 4.7 in units of s_V);
    with ``input_noise`` > 0 and a ``key``, the segments' n_M + 1 input values carry
    N(0, (input_noise s_V)^2) noise drawn from ``key`` (module docstring)."""
    rollout = make_rollout(model)
    n_m = model.config.n_m

    def one(params, norm, v, u, dv):
        pred = rollout(params, norm, v[:n_m + 1] + dv, u[:n_m], u[n_m:n_m + n_r])
        err = (pred - v[n_m + 1:n_m + 1 + n_r]) / norm.v_std[None, :]
        return jnp.mean(jnp.sum(err**2, axis=-1))

    def loss(params, norm, seg: Segments, key=None):
        shape = (seg.v.shape[0], n_m + 1, 2)
        if input_noise > 0 and key is not None:
            dv = input_noise * norm.v_std[None, None, :] * jax.random.normal(key, shape,
                                                                          seg.v.dtype)
        else:
            dv = jnp.zeros(shape, seg.v.dtype)
        return jnp.mean(jax.vmap(one, in_axes=(None, None, 0, 0, 0))(params, norm, seg.v,
                                                                      seg.u, dv))

    return loss


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    schedule = optax.exponential_decay(cfg.lr, transition_steps=1, decay_rate=cfg.decay)
    return optax.adam(schedule)


def make_trainer(model: Model, cfg: TrainConfig):
    """Returns ``(init(key, params) -> TrainState, run(state, norm, pool) -> (state,
    losses[steps_per_call]), evaluate(params, norm, segs) -> loss)``; ``run`` is jitted."""
    opt = make_optimizer(cfg)
    loss_fn = multistep_loss(model, cfg.n_r, cfg.input_noise)

    def init(key, params) -> TrainState:
        return TrainState(params, opt.init(params), jnp.int32(0), key)

    def one_step(state: TrainState, norm, pool: Segments):
        # Without noise the key is split as it always was, so such runs stay reproducible.
        if cfg.input_noise > 0:
            key, batch_key, noise_key = jax.random.split(state.key, 3)
        else:
            (key, batch_key), noise_key = jax.random.split(state.key), None
        idx = jax.random.randint(batch_key, (cfg.batch,), 0, pool.v.shape[0])
        loss, grads = jax.value_and_grad(loss_fn)(state.params, norm,
                                                  Segments(pool.v[idx], pool.u[idx]), noise_key)
        updates, opt_state = opt.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        return TrainState(params, opt_state, state.step + 1, key), loss

    @jax.jit
    def run(state, norm, pool):
        return jax.lax.scan(lambda s, _: one_step(s, norm, pool), state, None,
                            length=cfg.steps_per_call)

    evaluate = jax.jit(loss_fn)
    return init, run, evaluate


def build_pools(model_cfg: FMLConfig, cfg: TrainConfig, train, val, key):
    """Segment pools for training and validation data sets (``Dataset``s)."""
    n_l = model_cfg.n_m + 1 + cfg.n_r
    k_train, k_val = jax.random.split(key)
    n_step = train.u.shape[1]
    pool = make_segments(train.V, train.u,
                         sample_starts(k_train, len(train.re), n_step, n_l, cfg.n_b), n_l)
    vpool = make_segments(val.V, val.u,
                          sample_starts(k_val, len(val.re), n_step, n_l, cfg.n_b), n_l)
    return pool, vpool


def normalizer_from(train) -> Normalizer:
    return Normalizer.fit(np.asarray(train.V), np.asarray(train.u))
