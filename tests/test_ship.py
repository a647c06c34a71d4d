"""Shipped assets assembled from a reproduce folder: every file the manifest names loads
with the preset's configs, and a bad source leaves the old assets in place."""

import json

import numpy as np
import pytest

from jaxfml import presets
from jaxfml.cli import main
from jaxfml.control.baselines import read_settings
from jaxfml.control.train_ppo import load_policy
from jaxfml.data import load_dataset
from jaxfml.errors import ConfigError
from jaxfml.fml.checkpoint import load_fml
from jaxfml.io import digest
from jaxfml.ship import ship


def test_ship_assembles_what_the_manifest_names(tiny_run, tmp_path):
    dest = tmp_path / "assets" / "tiny"
    main(["ship", str(tiny_run), "--preset", "tiny", "--to", str(dest)])
    manifest = json.loads((dest / "manifest.json").read_text())
    assert manifest["preset"] == "tiny" and manifest["format"] == "jaxfml.assets.v1"
    # The packages and CPU of the reproduce calls that made the folder, and of the ship.
    calls = json.loads((tiny_run / "timing.json").read_text())["calls"]
    env = manifest["environment"]
    assert [c["environment"] for c in env["reproduce_calls"]] == [c["environment"]
                                                                   for c in calls]
    assert env["ship"]["packages"]["numpy"] == np.__version__
    for m, entry in manifest["models"].items():
        cfg = presets.data_config("tiny", m)
        assert entry["data_config"] == json.loads(json.dumps(cfg.to_dict()))
        assert load_dataset(dest / entry["data_dir"], expect=cfg).config == cfg
        _, _, _, info = load_fml(dest / entry["fml_dir"], expect=presets.fml_config("tiny", m))
        assert info["summary"]["data_key"] == cfg.key()
    for m in presets.MODELS:
        pol = manifest["policies"][f"ppo_{m}"]
        model, params, norm, _ = load_fml(dest / manifest["models"][m]["fml_dir"])
        _, _, pinfo = load_policy(dest / pol["policy_dir"], n_m=model.config.n_m)
        assert pinfo["fml_digest"] == digest(params, norm, model.config.to_dict())
        summary = json.loads((tiny_run / "ppo" / m / "surrogate_eval.json").read_text())
        assert pol["surrogate_reduction_pct"] == summary["summary"]["ppo_pct"]
        ref = manifest["refined"][m]
        report = json.loads((dest / ref["report"]).read_text())
        last = [r for r in report["rows"] if r["round"] == ref["rounds"]]
        assert [r["cd_err"] for r in ref["final_round"]] == [r["cd_err"] for r in last]
        assert ref["base_data_key"] == presets.data_config("tiny", m).key()
        rsum = json.loads((dest / ref["ppo_dir"] / "surrogate_eval.json").read_text())
        assert ref["ppo_surrogate_reduction_pct"] == rsum["summary"]["ppo_pct"]
        # The shipped policy is the one the refinement chose, trained on its round's model.
        final = json.loads((tiny_run / "refine" / m / "final.json").read_text())
        chosen = ref["ppo_round"]
        assert chosen == final["ppo_round"] == int(np.argmax(
            final["ppo_selection"]["reduction_pct"]))
        assert ref["ppo_cfd_reduction_pct"] == final["ppo_selection"]["cfd_reduction_pct"][
            chosen]
        trained_on = (tiny_run / "fml" / m if chosen == 0 else
                      tiny_run / "refine" / m / f"round_{chosen:02d}" / "fml")
        model, params, norm, _ = load_fml(trained_on)
        _, _, pinfo = load_policy(dest / ref["ppo_dir"], n_m=model.config.n_m)
        assert pinfo["fml_digest"] == digest(params, norm, model.config.to_dict())
        runs = sorted(p.name for p in (dest / ref["measured"]).glob("runs_*.npz"))
        assert runs == sorted(f"runs_{c}.npz" for c in {r["controller"] for r in last})
        with np.load(dest / ref["measured"] / runs[0]) as f:
            assert f["eval"].any()
        # The residual policy (FML-1): trained on the final model around the closed loop's
        # PD law.
        if m not in presets.RESIDUAL_PPO_MODELS:
            assert "ppo_residual_dir" not in ref
            assert not (dest / "refined" / m / "ppo_residual").exists()
            continue
        _, _, rinfo = load_policy(dest / ref["ppo_residual_dir"], n_m=model.config.n_m)
        model, params, norm, _ = load_fml(dest / ref["fml_dir"])
        assert rinfo["fml_digest"] == digest(params, norm, model.config.to_dict())
        assert rinfo["ppo"]["residual"] > 0
        assert rinfo["ppo"]["base_gains"] == read_settings(
            dest / ref["baselines"])["lift_pd"]
        rsum = json.loads((dest / ref["ppo_residual_dir"] / "surrogate_eval.json").read_text())
        assert ref["ppo_residual_surrogate_reduction_pct"] == rsum["summary"]["ppo_pct"]


def test_ship_refuses_other_presets_and_unfinished_runs_and_keeps_the_old(tiny_run,
                                                                          tmp_path):
    dest = tmp_path / "assets" / "tiny"
    ship(tiny_run, dest, "tiny")
    before = (dest / "manifest.json").read_text()
    with pytest.raises(ConfigError, match="not 'quick'"):
        ship(tiny_run, tmp_path / "other", "quick")
    partial = tmp_path / "partial"
    partial.mkdir()
    (partial / "config.json").write_text(json.dumps({"preset": "tiny"}))
    with pytest.raises(ConfigError, match="missing"):
        ship(partial, dest, "tiny")
    assert (dest / "manifest.json").read_text() == before
    (tiny_run / "timing.json").rename(tiny_run / "timing.json.good")
    (tiny_run / "timing.json").write_text('{"calls": [')
    try:
        with pytest.raises(ConfigError, match="timing.json is not valid JSON"):
            ship(tiny_run, dest, "tiny")
    finally:
        (tiny_run / "timing.json.good").replace(tiny_run / "timing.json")
    assert (dest / "manifest.json").read_text() == before
    assert not (tmp_path / "assets" / "tiny.tmp").exists()
