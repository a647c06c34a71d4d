"""The models shipped with the package, assembled from one ``jaxfml reproduce`` folder.

``ship(root, dest, preset)`` copies what the demo, the tests and the README read from a
finished reproduce run into ``jaxfml/assets/<preset>`` and writes its ``manifest.json``:

* ``data/<model>_<preset>``: the base data set of each model (FML-1, FML-2);
* ``fml/<model>_<preset>``, ``ppo/<model>_<preset>``: the flow maps trained on them and the
  PPO policies trained on those;
* ``refined/<model>/{fml,ppo,ppo_residual,measured,refine.json,refine.md,baselines.json}``:
  the last round's model of the closed-loop refinement, the PPO policy it chose among the
  rounds', the residual PPO policy trained on that model around the closed loop's PD law
  (``presets.RESIDUAL_PPO_MODELS``), the CFD runs it was measured on (the final round's
  noise-free runs from the developed state, which that model was not trained on) and the
  baseline sweep whose settings the classical laws take (the round it chose); ``ppo_fml``
  beside them when the chosen policy was trained on a model of a round in between;

The manifest records the configs, the PPO policy's surrogate score beside the best
classical baseline and the final round's per-controller errors, so that ``tests/
test_artifacts.py`` can recompute each from the shipped files, and the packages and CPU of
the reproduce calls and of the ship (:mod:`jaxfml.provenance`). The destination is written
beside itself and swapped in at the end, so an interrupted ship leaves the old assets.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from jaxfml.errors import ConfigError
from jaxfml.io import atomic_write_json

FORMAT = "jaxfml.assets.v1"
_SKIP = shutil.ignore_patterns("ckpt", "*.png")
"""Left out of the copies: training checkpoints (the exported model beside them is what
loads) and figures."""
_FINAL_KEYS = ("controller", "re", "cfd_reduction_pct", "surrogate_reduction_pct", "cd_err",
               "cl_err")


def _read(path: Path) -> dict:
    if not path.exists():
        raise ConfigError(f"{path} is missing: run `jaxfml reproduce` to the end first")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ConfigError(f"{path} is not valid JSON ({err}): rerun the stage that "
                          f"wrote it") from err


def _score(ppo_dir: Path) -> tuple[float, str, float]:
    """(PPO's surrogate reduction, the best baseline's name, its reduction) from the
    comparison ``train-ppo`` wrote beside the policy."""
    summary = _read(ppo_dir / "surrogate_eval.json")["summary"]
    return summary["ppo_pct"], summary["baseline_best"], summary["baseline_best_pct"]


def _models(root: Path, preset: str, tmp: Path) -> dict:
    from jaxfml import presets

    out = {}
    for m in presets.MODELS:
        name = presets.run_name(preset, m)
        data, fml = root / "data" / m, root / "fml" / m
        cfg = _read(data / "config.json")
        shutil.copytree(data, tmp / "data" / name)
        shutil.copytree(fml, tmp / "fml" / name, ignore=_SKIP)
        out[m] = {"data_config": cfg["config"], "data_dir": f"data/{name}",
                  "fml_dir": f"fml/{name}"}
    return out


def _policies(root: Path, preset: str, tmp: Path) -> dict:
    from jaxfml import presets

    out = {}
    for m in presets.MODELS:
        name = presets.run_name(preset, m)
        src = root / "ppo" / m
        ppo_pct, best, best_pct = _score(src)
        shutil.copytree(src, tmp / "ppo" / name, ignore=_SKIP)
        out[f"ppo_{m}"] = {"fml": m, "policy_dir": f"ppo/{name}",
                           "surrogate_reduction_pct": ppo_pct, "baseline_best": best,
                           "baseline_best_pct": best_pct}
    return out


def _refined(root: Path, preset: str, tmp: Path) -> dict:
    from jaxfml import presets
    from jaxfml.refine import cfd_pct

    out = {}
    for m in presets.MODELS:
        src, dst = root / "refine" / m, tmp / "refined" / m
        final, report = _read(src / "final.json"), _read(src / "refine.json")
        rounds = int(final["rounds"])
        # The last round's folder inside ``src`` (final.json's paths are relative to where
        # refine ran); with no rounds the refinement measured the base models alone. The
        # policy is the round's that the refinement chose (round 0: the base policy).
        last = src / f"round_{rounds:02d}"
        chosen = int(final.get("ppo_round", rounds))
        pair = (last / "fml" if rounds else root / "fml" / m,
                src / f"round_{chosen:02d}" / "ppo" if chosen else root / "ppo" / m)
        shutil.copytree(pair[0], dst / "fml", ignore=_SKIP)
        shutil.copytree(pair[1], dst / "ppo", ignore=_SKIP)
        # The surrogate the chosen policy was trained on, so that its score can be
        # recomputed from the assets: the base model, the refined one, or a round between.
        if 0 < chosen < rounds:
            shutil.copytree(src / f"round_{chosen:02d}" / "fml", dst / "ppo_fml", ignore=_SKIP)
        name = presets.run_name(preset, m)
        ppo_fml = (f"fml/{name}" if chosen == 0 else
                   f"refined/{m}/fml" if chosen == rounds else f"refined/{m}/ppo_fml")
        (dst / "measured").mkdir(parents=True)
        for runs in sorted(last.glob("runs_*.npz")):
            shutil.copy2(runs, dst / "measured" / runs.name)
        for file in ("refine.json", "refine.md"):
            shutil.copy2(src / file, dst / file)
        # The classical laws' settings: the sweep of the round whose PD law did best on the
        # CFD (refine.choose_baselines; a refinement from before that rule: the last round's).
        law = int(final.get("baseline_round", rounds))
        shutil.copy2((src / f"round_{law:02d}" / "ppo" if law else root / "ppo" / m)
                     / "surrogate_eval.json", dst / "baselines.json")
        ppo_pct, best, best_pct = _score(pair[1])
        out[m] = {"fml_dir": f"refined/{m}/fml", "ppo_dir": f"refined/{m}/ppo",
                  "ppo_fml_dir": ppo_fml,
                  "ppo_surrogate_reduction_pct": ppo_pct, "baseline_best": best,
                  "baseline_best_pct": best_pct,
                  "report": f"refined/{m}/refine.json", "measured": f"refined/{m}/measured",
                  "from": {"fml_dir": f"fml/{name}", "ppo_dir": f"ppo/{name}"},
                  "rounds": rounds, "ppo_round": chosen,
                  "baselines": f"refined/{m}/baselines.json", "baseline_round": law,
                  "base_data_key": report["data_key"],
                  "final_round": [{k: r[k] for k in _FINAL_KEYS} for r in report["rows"]
                                  if r["round"] == rounds],
                  "ppo_cfd_reduction_pct": cfd_pct(report["rows"], chosen)}
        if m in presets.RESIDUAL_PPO_MODELS:
            # The residual PPO policy, trained on the final model around the closed loop's
            # PD law.
            shutil.copytree(root / "ppo_residual" / m, dst / "ppo_residual", ignore=_SKIP)
            out[m]["ppo_residual_dir"] = f"refined/{m}/ppo_residual"
            out[m]["ppo_residual_surrogate_reduction_pct"] = _score(dst / "ppo_residual")[0]
    return out


def _environments(root: Path) -> dict:
    """The packages and CPU of every reproduce call that made ``root`` (its
    ``timing.json``; calls from before the record existed give None) and of this ship."""
    from jaxfml.provenance import environment

    timing = root / "timing.json"
    calls = _read(timing).get("calls", []) if timing.exists() else []
    return {"reproduce_calls": [{"started": c.get("started"),
                                 "environment": c.get("environment")} for c in calls],
            "ship": environment()}


def ship(root, dest, preset: str = "quick") -> Path:
    """Assembles ``dest`` (the package's assets of ``preset``) from the reproduce folder
    ``root``; returns the manifest's path.

    Raises:
      ConfigError: ``root`` is not a finished reproduce of ``preset``.
    """
    root, dest = Path(root), Path(dest)
    made = _read(root / "config.json").get("preset")
    if made != preset:
        raise ConfigError(f"{root} is a reproduce of preset {made!r}, not {preset!r}")
    tmp, old = dest.with_name(dest.name + ".tmp"), dest.with_name(dest.name + ".old")
    for stale in (tmp, old):
        shutil.rmtree(stale, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        manifest = {"format": FORMAT, "preset": preset,
                    "made_with": "this package's own pipeline (float32, 2-core CPU)",
                    "commands": [f"jaxfml reproduce --preset {preset} --out {root}",
                                 f"jaxfml ship {root} --preset {preset}"],
                    "models": _models(root, preset, tmp),
                    "policies": _policies(root, preset, tmp),
                    "refined": _refined(root, preset, tmp),
                    "environment": _environments(root)}
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    atomic_write_json(tmp / "manifest.json", manifest)
    if dest.exists():
        dest.rename(old)
    tmp.rename(dest)
    shutil.rmtree(old, ignore_errors=True)
    return dest / "manifest.json"
