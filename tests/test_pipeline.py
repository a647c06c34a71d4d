"""Tiny end to end: CFD data -> FML training -> checkpoint -> rollout -> open-loop check."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfml import presets
from jaxfml.cli import main
from jaxfml.data import load_dataset
from jaxfml.fml.checkpoint import CheckpointError, load_fml
from jaxfml.fml.fit import fit
from jaxfml.fml.model import FMLConfig
from jaxfml.fml.rollout import make_rollout
from jaxfml.fml.train import TrainConfig


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipe")
    common = ["--preset", "tiny", "--model", "fml1", "--cache", str(root / "cache")]
    main(["generate", *common, "--out", str(root / "data")])
    main(["train-fml", *common, "--data", str(root / "data"), "--out", str(root / "fml")])
    return root


def test_cli_pipeline_produces_a_usable_model(tiny_run):
    model, params, norm, info = load_fml(tiny_run / "fml",
                                         expect=presets.fml_config("tiny", "fml1"))
    assert info["summary"]["steps"] == presets.train_config("tiny", "fml1").steps
    history = json.loads((tiny_run / "fml" / "history.json").read_text())
    assert history["train_loss"][-1] < history["train_loss"][0]
    ds = load_dataset(tiny_run / "data")
    n_m = model.config.n_m
    pred = jax.jit(make_rollout(model))(params, norm, jnp.asarray(ds.V[0, :n_m + 1]),
                                        jnp.asarray(ds.u[0, :n_m]),
                                        jnp.asarray(ds.u[0, n_m:n_m + 10]))
    assert pred.shape == (10, 2) and bool(jnp.all(jnp.isfinite(pred)))
    # A barely trained model still tracks the mean drag of the data to 10%.
    assert abs(float(pred[:, 0].mean()) / float(ds.V[:, :, 0].mean()) - 1) < 0.1


def test_validate_fml_writes_table_and_figure(tiny_run, capsys):
    out = tiny_run / "val"
    main(["validate-fml", "--preset", "tiny", "--model", "fml1", "--model-dir",
          str(tiny_run / "fml"), "--runs", "2", "--out", str(out), "--cache",
          str(tiny_run / "cache")])
    report = json.loads((out / "open_loop_fml1.json").read_text())
    assert report["rows"][0]["n_traj"] == 2 and report["rows"][0]["re"] == 120.0
    assert report["rows"][0]["cd_rel_l2_mean"] < 0.1
    assert (out / "open_loop_fml1.png").stat().st_size > 10_000
    assert "C_D rel. L2" in capsys.readouterr().out


def test_checkpoint_refuses_mismatch_and_resumes(tiny_run, tmp_path):
    with pytest.raises(CheckpointError, match="expected"):
        load_fml(tiny_run / "fml", expect=FMLConfig(n_m=20))
    ds = load_dataset(tiny_run / "data")
    cfg = presets.fml_config("tiny", "fml1")
    tc = presets.train_config("tiny", "fml1")
    run = tmp_path / "run"
    fit(ds, cfg, tc, run, progress=False)
    with pytest.raises(CheckpointError, match="another"):
        fit(ds, cfg, TrainConfig(**{**tc.to_dict(), "lr": 1e-3}), run, progress=False)
    # A run stopped at tc.steps and resumed to 2 tc.steps equals one uninterrupted run.
    resumed = fit(ds, cfg, tc, tmp_path / "run2", progress=False)
    resumed = fit(ds, cfg, TrainConfig(**{**tc.to_dict(), "steps": 2 * tc.steps}),
                  tmp_path / "run2", progress=False)
    straight = fit(ds, cfg, TrainConfig(**{**tc.to_dict(), "steps": 2 * tc.steps}),
                   tmp_path / "run3", progress=False)
    assert resumed["steps"] == 2 * tc.steps
    np.testing.assert_allclose(resumed["final_val_loss"], straight["final_val_loss"],
                               rtol=1e-5)
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "model.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="cannot read"):
        load_fml(tmp_path / "broken")
    assert np.isfinite(resumed["final_val_loss"])


def test_ppo_and_mpc_on_the_tiny_surrogate(tiny_run, capsys):
    from jaxfml.cfd import ConfigError
    from jaxfml.control.train_ppo import load_policy

    out = tiny_run / "ppo"
    main(["train-ppo", "--preset", "tiny", "--model", "fml1", "--fml-dir", str(tiny_run / "fml"),
          "--out", str(out), "--cache", str(tiny_run / "cache")])
    assert "wall_s" in capsys.readouterr().out
    summary = json.loads((out / "surrogate_eval.json").read_text())
    for name in ("zero", "ppo", "mpc"):
        assert np.isfinite(summary[name]["cd_mean"]) and len(summary[name]["u"]) == 200
        assert max(abs(x) for x in summary[name]["u"]) <= 1.0
    assert summary["zero"]["u_abs"] == 0.0
    policy, params, info = load_policy(out, n_m=presets.fml_config("tiny", "fml1").n_m)
    obs = jnp.zeros(3 * info["n_m"] + 2) + jnp.asarray(info["obs_shift"])
    assert -1.0 <= float(policy(params, obs)) <= 1.0
    with pytest.raises(ConfigError, match="n_M"):
        load_policy(out, n_m=20)
    assert (out / "learning_curve.png").exists()
