import dataclasses
import importlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from jaxfml import presets
from jaxfml.cfd import ConfigError
from jaxfml.data import DatasetError, generate, load_dataset
from jaxfml.data.generate import plan

gen_mod = importlib.import_module("jaxfml.data.generate")


@pytest.fixture(scope="module")
def tiny_cfg():
    return presets.data_config("tiny", "fml2")


@pytest.fixture(scope="module")
def tiny_data(tiny_cfg, tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    out = generate(tiny_cfg, root / "ds", cache_dir=root / "cache", progress=False)
    return out, root / "cache"


def test_plan_is_deterministic_and_in_range(tiny_cfg):
    re0, k0, s0 = plan(tiny_cfg, 3)
    re1, k1, s1 = plan(tiny_cfg, 3)
    u0, u1 = s0.offset, s1.offset
    assert s0.open_loop and re0 == re1 and k0 == k1 and np.array_equal(u0, u1)
    assert 100.0 <= re0 <= 150.0 and abs(re0 * 100 - round(re0 * 100)) < 1e-6
    assert 0 <= k0 <= tiny_cfg.n_phase
    assert u0.shape == (tiny_cfg.n_step,) and np.abs(u0).max() <= 1.0
    others = np.stack([plan(tiny_cfg, j)[2].offset for j in range(4)])
    assert len({tuple(r) for r in others}) == 4  # every trajectory has its own controls


def test_tilted_re_density(tiny_cfg):
    tilted = dataclasses.replace(tiny_cfg, re_tilt=2.0)
    # Density 1 + 2 x on x = (Re - 100) / 50: F(1/2) = (1/2 + 1/4) / 2 = 3/8, so the
    # draw u = 3/8 is the middle of the range; the ends map to the ends.
    assert tilted.draw_re(0.375) == pytest.approx(125.0)
    assert tilted.draw_re(0.0) == 100.0 and tilted.draw_re(1.0) == pytest.approx(150.0)
    assert tiny_cfg.draw_re(0.375) == pytest.approx(118.75)
    upper = np.mean([plan(tilted, j)[0] > 125.0 for j in range(400)])
    assert upper == pytest.approx(5 / 8, abs=0.07)  # 1 - F(1/2), against 1/2 untilted
    # The untilted draw and key are those of data sets made before the field existed.
    assert "re_tilt" not in tiny_cfg.to_dict() and tilted.key() != tiny_cfg.key()
    assert type(tiny_cfg).from_dict(tilted.to_dict()) == tilted
    with pytest.raises(ConfigError, match="re_tilt"):
        dataclasses.replace(presets.data_config("tiny", "fml1"), re_tilt=1.0)


def test_generated_layout(tiny_cfg, tiny_data):
    ds = load_dataset(tiny_data[0], expect=tiny_cfg)
    assert ds.V.shape == (4, tiny_cfg.n_step + 1, 2) and ds.u.shape == (4, tiny_cfg.n_step)
    assert np.all(np.isfinite(ds.V)) and np.all(ds.V[:, :, 0] > 0)  # drag is positive
    np.testing.assert_array_equal(ds.index, np.arange(4))
    for j in range(4):
        np.testing.assert_array_equal(ds.u[j], plan(tiny_cfg, j)[2].offset)
        assert ds.re[j] == plan(tiny_cfg, j)[0]
    cfg = json.loads((tiny_data[0] / "config.json").read_text())
    assert cfg["format"] == "jaxfml.dataset.v1" and "version" in cfg


def test_interrupted_generation_resumes_to_the_same_data(tiny_cfg, tiny_data, tmp_path,
                                                         monkeypatch):
    real = gen_mod.run_chunk
    calls = []

    def dies_on_second(cfg, members, cache_dir, progress=False):
        calls.append(members)
        if len(calls) == 2:
            raise KeyboardInterrupt("killed mid-way")
        return real(cfg, members, cache_dir, progress)

    monkeypatch.setattr(gen_mod, "run_chunk", dies_on_second)
    out = tmp_path / "ds"
    with pytest.raises(KeyboardInterrupt):
        generate(tiny_cfg, out, cache_dir=tiny_data[1], progress=False)
    assert (out / "chunk_00000.npz").exists() and not (out / "chunk_00001.npz").exists()
    assert not list(out.glob("*.tmp"))
    with pytest.raises(DatasetError, match="incomplete"):
        load_dataset(out)
    monkeypatch.setattr(gen_mod, "run_chunk", real)
    mtime = (out / "chunk_00000.npz").stat().st_mtime_ns
    generate(tiny_cfg, out, cache_dir=tiny_data[1], progress=False)
    assert (out / "chunk_00000.npz").stat().st_mtime_ns == mtime  # skipped, not redone
    a, b = load_dataset(out), load_dataset(tiny_data[0])
    np.testing.assert_allclose(a.V, b.V, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(a.u, b.u)


def test_mismatched_and_corrupted_data_sets(tiny_cfg, tiny_data, tmp_path):
    other = presets.data_config("tiny", "fml2", seed=1)
    with pytest.raises(DatasetError, match="another config"):
        load_dataset(tiny_data[0], expect=other)
    with pytest.raises(DatasetError, match="another config"):
        generate(other, tiny_data[0], progress=False)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text((tiny_data[0] / "config.json").read_text())
    blob = (tiny_data[0] / "chunk_00000.npz").read_bytes()
    (bad / "chunk_00000.npz").write_bytes(blob[: len(blob) // 2])
    (bad / "chunk_00001.npz").write_bytes((tiny_data[0] / "chunk_00001.npz").read_bytes())
    with pytest.raises(DatasetError, match="corrupted"):
        load_dataset(bad)


def test_diverging_trajectory_is_left_out(tiny_cfg, tiny_data, tmp_path, monkeypatch):
    real = gen_mod.developed_states

    def one_blows_up(cfg, res, **kw):
        state, hist, dev = real(cfg, res, **kw)
        u = state.u.data.at[1].multiply(50.0)
        return state._replace(u=state.u.__class__(u, state.u.offset, state.u.grid)), hist, dev

    monkeypatch.setattr(gen_mod, "developed_states", one_blows_up)
    arrays = gen_mod.run_chunk(tiny_cfg, [0, 1], tiny_data[1])
    assert list(arrays["index"]) == [0] and list(arrays["failed"]) == [1]
    assert np.all(np.isfinite(arrays["V"]))


def test_sharded_generation_matches_single_device(tiny_cfg, tiny_data, tmp_path):
    """Two host devices (XLA_FLAGS) shard each chunk's batch; the data are the same."""
    code = (
        "import jax, sys; assert jax.device_count() == 2\n"
        "from jaxfml import presets\nfrom jaxfml.data import generate\n"
        "generate(presets.data_config('tiny', 'fml2'), sys.argv[1], cache_dir=sys.argv[2],"
        " progress=False)\n")
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out = tmp_path / "sharded"
    subprocess.run([sys.executable, "-c", code, str(out), str(tiny_data[1])], env=env,
                   check=True, timeout=600)
    a, b = load_dataset(out), load_dataset(tiny_data[0])
    np.testing.assert_allclose(a.V, b.V, rtol=1e-5, atol=1e-5)


def test_raising_n_sim_extends_the_data_set(tiny_cfg, tiny_data, tmp_path, monkeypatch):
    import dataclasses
    import shutil

    out = tmp_path / "ds"
    shutil.copytree(tiny_data[0], out)
    bigger = dataclasses.replace(tiny_cfg, n_sim=6)
    real = gen_mod.run_chunk
    simulated = []

    def spy(cfg, members, cache_dir, progress=False):
        simulated.append(members)
        return real(cfg, members, cache_dir, progress)

    monkeypatch.setattr(gen_mod, "run_chunk", spy)
    generate(bigger, out, cache_dir=tiny_data[1], progress=False)
    assert simulated == [[4, 5]]  # only the new chunk ran
    a, b = load_dataset(out, expect=bigger), load_dataset(tiny_data[0])
    assert len(a.re) == 6
    np.testing.assert_array_equal(a.V[:4], b.V)
    with pytest.raises(DatasetError, match="another config"):
        load_dataset(out, expect=tiny_cfg)


@pytest.mark.parametrize("field, value", [
    ("n_sim", 2.5), ("chunk", 2.5), ("n_sim", True), ("seed", -1), ("phase_window", float("nan")),
    ("phase_window", -1.0), ("spin_up_t_min", -5.0), ("spin_up_t_max", float("inf")),
    ("re_quantum", -0.01), ("t_sim", float("nan")), ("re_tilt", -0.5),
])
def test_data_config_refuses_unusable_values(tiny_cfg, field, value):
    with pytest.raises(ConfigError, match=field):
        dataclasses.replace(tiny_cfg, **{field: value})


def test_appended_trajectories_change_the_key_and_are_checked(tiny_cfg, tiny_data):
    ds = load_dataset(tiny_data[0])
    more = ds.append(ds.V[:2] * 1.01, ds.u[:2], ds.re[:2], ds.index[:2] + 100, "runs-a")
    assert len(more.re) == len(ds.re) + 2 and more.sources == ("runs-a",)
    assert ds.key() == tiny_cfg.key() and more.key() not in (ds.key(), tiny_cfg.key())
    assert more.append(ds.V[:1], ds.u[:1], ds.re[:1], ds.index[:1], "runs-b").key() \
        != more.key()
    train, val = more.split(0.25)
    assert train.sources == val.sources == ("runs-a",)
    with pytest.raises(DatasetError, match="shapes"):
        ds.append(ds.V[:2, :-1], ds.u[:2, :-1], ds.re[:2], ds.index[:2], "short")
    bad = ds.V[:1].copy()
    bad[0, 3, 1] = np.nan
    with pytest.raises(DatasetError, match="non-finite"):
        ds.append(bad, ds.u[:1], ds.re[:1], ds.index[:1], "nan")
