"""Named presets: ``tiny`` (tests), ``quick`` (a laptop CPU in minutes) and ``paper``
(the paper's settings, for a GPU). All run the same code (DESIGN.md decision 8)."""

from __future__ import annotations

from jaxfml.cfd.config import ConfigError, CylinderConfig
from jaxfml.data.config import DataConfig
from jaxfml.fml.model import FML1, FML2, FMLConfig
from jaxfml.fml.train import TrainConfig

PRESETS = ("tiny", "quick", "paper")
MODELS = ("fml1", "fml2")

_CFD = {
    "tiny": dict(cells_per_d=8, x_range=(-3.0, 6.0), y_range=(-3.0, 3.0), re_min=100.0,
                 re_max=150.0),
    "quick": dict(cells_per_d=14, re_min=100.0, re_max=500.0),
    "paper": dict(cells_per_d=20, re_min=100.0, re_max=1000.0),
}
_RE = {"fml1": {"tiny": (120.0, 120.0), "quick": (300.0, 300.0), "paper": (300.0, 300.0)},
       "fml2": {"tiny": (100.0, 150.0), "quick": (100.0, 500.0), "paper": (100.0, 500.0)}}
_DATA = {
    "tiny": dict(n_sim=4, t_sim=4.0, chunk=2, phase_window=1.0, spin_up_t_min=2.0,
                 spin_up_t_max=4.0),
    "quick": dict(n_sim=32, t_sim=40.0, chunk=8),
    "paper": dict(n_sim=64, t_sim=100.0, chunk=16),
}
_TRAIN = {
    "tiny": dict(steps=40, batch=64, n_b=8, steps_per_call=20, val_fraction=0.25),
    "quick": dict(steps=20_000, batch=4096, n_b=400, steps_per_call=500),
    "paper": dict(steps=100_000, batch=4096, n_b=1000, steps_per_call=1000),
}


def _check(preset: str, model: str) -> None:
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose from {PRESETS}")
    if model not in MODELS:
        raise ConfigError(f"unknown model {model!r}; choose from {MODELS}")


def cfd_config(preset: str) -> CylinderConfig:
    _check(preset, "fml1")
    return CylinderConfig(**_CFD[preset])


def data_config(preset: str, model: str, seed: int = 0) -> DataConfig:
    _check(preset, model)
    return DataConfig(cfd=cfd_config(preset), re_range=_RE[model][preset], seed=seed,
                      **_DATA[preset])


def fml_config(preset: str, model: str) -> FMLConfig:
    """The paper's networks; ``tiny`` shrinks them for the test suite."""
    _check(preset, model)
    if preset == "tiny":
        return FMLConfig(n_m=4 if model == "fml1" else 6, hidden=(16, 16))
    return FML1 if model == "fml1" else FML2


def train_config(preset: str, model: str) -> TrainConfig:
    _check(preset, model)
    return TrainConfig(**_TRAIN[preset])


def validation_cases(preset: str, model: str):
    """(Reynolds numbers, horizon) of the open-loop checks: the paper's for ``quick`` and
    ``paper``; Re inside the small solver range for ``tiny``."""
    from jaxfml.fml.validate import CASES

    _check(preset, model)
    if preset == "tiny":
        return ((120.0,), 2.0) if model == "fml1" else ((110.0, 140.0), 1.0)
    return CASES[model]


def ppo_config(preset: str):
    """PPO sizes: the paper's 5,000 episodes (10^6 samples) for ``paper``."""
    from jaxfml.control.ppo import PPOConfig

    _check(preset, "fml1")
    return {"tiny": PPOConfig(n_envs=2, episodes=4, minibatches=2, hidden=(32, 32)),
            "quick": PPOConfig(n_envs=50, episodes=1000),
            "paper": PPOConfig(n_envs=50, episodes=5000)}[preset]


def mpc_config(preset: str):
    from jaxfml.control.mpc import MPCConfig

    _check(preset, "fml1")
    return MPCConfig(iters=5) if preset == "tiny" else MPCConfig()


def control_reynolds(preset: str, model: str) -> tuple[float, ...]:
    """Re of the developed histories control episodes start from: FML-1 its Re; FML-2 the
    ends and middle of its range (Re stays hidden from the controllers)."""
    _check(preset, model)
    lo, hi = _RE[model][preset]
    return (lo,) if lo == hi else (lo, 0.5 * (lo + hi), hi)
