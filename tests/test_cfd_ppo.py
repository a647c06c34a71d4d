import json

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from jaxfml import presets
from jaxfml.control import cfd_ppo
from jaxfml.control.ppo import PPOConfig
from jaxfml.control.train_ppo import load_policy
from jaxfml.errors import CheckpointError

CFD = presets.cfd_config("tiny")
CFG = PPOConfig(n_envs=2, episodes=4, minibatches=2, hidden=(16, 16))
KW = dict(n_m=4, phases=(0.0,), spin_up=presets.spin_up_kwargs("tiny"), progress=False)


def _params(folder):
    d = ocp.StandardCheckpointer().restore(folder.absolute() / "policy")
    return jax.tree_util.tree_leaves(d)


def test_an_interrupted_cfd_ppo_run_resumes_bit_for_bit(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    straight = cfd_ppo.train_ppo_cfd(CFD, [110.0, 140.0], CFG, tmp_path / "a", chunk=1,
                                     cache_dir=cache, **KW)
    assert straight["cfd_steps"] == 2 * 2 * 200 and straight["cfd_wall_s"] > 0

    class StopsAfterOne:
        def __init__(self, *a, **k):
            self.calls = 0

        def update(self, n):
            self.calls += 1
            if self.calls == 1:
                raise KeyboardInterrupt

        def set_postfix(self, **k):
            pass

        def close(self):
            pass

    monkeypatch.setattr(cfd_ppo, "tqdm", StopsAfterOne)
    with pytest.raises(KeyboardInterrupt):
        cfd_ppo.train_ppo_cfd(CFD, [110.0, 140.0], CFG, tmp_path / "b", chunk=1,
                              cache_dir=cache, **KW)
    assert not (tmp_path / "b" / "policy.json").exists()
    monkeypatch.undo()
    resumed = cfd_ppo.train_ppo_cfd(CFD, [110.0, 140.0], CFG, tmp_path / "b", chunk=1,
                                    cache_dir=cache, **KW)
    for x, y in zip(_params(tmp_path / "a"), _params(tmp_path / "b"), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    curve = lambda d: json.loads((d / "learning_curve.json").read_text())["mean_return"]
    assert curve(tmp_path / "a") == curve(tmp_path / "b") and len(curve(tmp_path / "a")) == 2
    assert resumed["final_mean_return"] == straight["final_mean_return"]
    # The policy loads like a surrogate-trained one (for `jaxfml control --ppo-dir`).
    fn, params, info = load_policy(tmp_path / "a", n_m=4)
    assert info["trained_on"] == "cfd" and abs(float(fn(params, np.zeros(14, np.float32)))) <= 1
    with pytest.raises(CheckpointError, match="other settings"):
        cfd_ppo.train_ppo_cfd(CFD, [110.0], CFG, tmp_path / "b", chunk=1, cache_dir=cache, **KW)
    # Both learning curves in one figure; a folder of an unfinished run is refused.
    fig = cfd_ppo.compare_curves({"cfd": tmp_path / "a", "again": tmp_path / "b"},
                                 tmp_path / "curves.png")
    assert fig.stat().st_size > 5_000
    with pytest.raises(CheckpointError, match="not a finished PPO run"):
        cfd_ppo.compare_curves({"none": tmp_path / "missing"}, tmp_path / "x.png")
