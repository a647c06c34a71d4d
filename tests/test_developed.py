import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfml.cfd import ConfigError, CylinderConfig, Sample
from jaxfml.cfd.developed import (
    DivergenceError,
    StateFileError,
    check_health,
    developed_states,
    load_state,
    save_state,
    spin_up,
)


def test_spin_up_resumes_from_checkpoint(small_cfg, tmp_path):
    ck = tmp_path / "spin.npz"
    re = [100.0, 130.0]
    _, hist_a, _ = spin_up(small_cfg, re, t_min=0.0, t_max=2.0, chunk_time=1.0,
                           checkpoint=ck, progress=False)
    assert hist_a.shape == (2, 20, 2) and ck.exists()
    # A run "killed" after 2.0 and restarted continues from the checkpoint ...
    state_b, hist_b, _ = spin_up(small_cfg, re, t_min=0.0, t_max=3.0, chunk_time=1.0,
                                 checkpoint=ck, progress=False)
    # ... and gives the same answer as one uninterrupted run.
    state_c, hist_c, _ = spin_up(small_cfg, re, t_min=0.0, t_max=3.0, chunk_time=1.0,
                                 progress=False)
    assert hist_b.shape == (2, 30, 2)
    np.testing.assert_allclose(hist_b, hist_c, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(state_b.time), 3.0, atol=1e-4)
    np.testing.assert_allclose(np.asarray(state_b.u.data), np.asarray(state_c.u.data), atol=1e-5)


def test_divergence_is_detected_and_last_good_state_kept(small_cfg, tmp_path):
    ck = tmp_path / "spin.npz"
    state, hist, dev = spin_up(small_cfg, [100.0], t_min=0.0, t_max=1.0, chunk_time=1.0,
                               checkpoint=ck, progress=False)
    blown = state._replace(u=state.u.__class__(state.u.data * 40.0, state.u.offset,
                                               state.u.grid))
    save_state(ck, small_cfg, blown, [100.0], hist, dev)
    with pytest.raises(DivergenceError, match=r"t = 1\.0") as err:
        spin_up(small_cfg, [100.0], t_min=0.0, t_max=2.0, chunk_time=1.0, checkpoint=ck,
                progress=False)
    assert err.value.saved == ck and ck.exists()
    assert abs(err.value.time - 1.0) < 1e-3


def test_check_health_names_the_interval():
    n = 6
    cd = np.ones((1, n))
    cd[0, 4] = np.nan
    s = Sample(cd, cd, np.zeros((1, n)), np.full((1, n), 0.3), np.isfinite(cd))
    with pytest.raises(DivergenceError, match=r"t = 12\.4"):
        check_health(s, np.array([12.0]))


def test_state_file_checks(small_cfg, tmp_path):
    state, hist, dev = spin_up(small_cfg, [100.0], t_min=0.0, t_max=0.5, chunk_time=0.5,
                               progress=False)
    path = save_state(tmp_path / "s.npz", small_cfg, state, [100.0], hist, dev)
    loaded, re, h, _ = load_state(path, small_cfg, [100.0])
    np.testing.assert_array_equal(np.asarray(loaded.p.data), np.asarray(state.p.data))
    other = CylinderConfig(cells_per_d=8, x_range=(-3.0, 6.0), y_range=(-3.0, 3.0),
                           re_min=100.0, re_max=150.0, q_max=0.05)
    with pytest.raises(StateFileError, match="another solver config"):
        load_state(path, other)
    with pytest.raises(StateFileError, match="Re"):
        load_state(path, small_cfg, [120.0])
    bad = tmp_path / "bad.npz"
    bad.write_bytes(path.read_bytes()[:200])
    with pytest.raises(StateFileError, match="cannot read"):
        load_state(bad, small_cfg)


def test_developed_states_cache_is_reused(small_cfg, tmp_path):
    kw = dict(cache_dir=tmp_path, progress=False, t_min=0.0, t_max=0.5, chunk_time=0.5)
    s1, h1, _ = developed_states(small_cfg, [100.0, 120.0], **kw)
    files = sorted(p.name for p in tmp_path.iterdir())
    assert len(files) == 2 and all(f.startswith("developed_") for f in files)
    s2, h2, _ = developed_states(small_cfg, [120.0], **kw)  # loaded, not recomputed
    np.testing.assert_array_equal(np.asarray(s2.u.data[0]), np.asarray(s1.u.data[1]))
    assert jax.tree_util.tree_structure(s1) == jax.tree_util.tree_structure(s2)
    assert jnp.asarray(s1.time).shape == (2,)


def test_repeated_re_spins_up_once(small_cfg, tmp_path, monkeypatch):
    import jaxfml.cfd.developed as dev

    seen = []
    real = dev.spin_up

    def spy(cfg, re, **kw):
        seen.append(list(re))
        return real(cfg, re, **kw)

    monkeypatch.setattr(dev, "spin_up", spy)
    state, hist, _ = developed_states(small_cfg, [110.0, 110.0, 125.0, 110.0],
                                      cache_dir=tmp_path, progress=False, t_min=0.0,
                                      t_max=0.5, chunk_time=0.5)
    assert seen == [[110.0, 125.0]]
    assert state.u.data.shape[0] == 4 and len(hist) == 4
    np.testing.assert_array_equal(np.asarray(state.u.data[0]), np.asarray(state.u.data[3]))


def test_spin_up_settings_are_part_of_the_cache_key(small_cfg, tmp_path):
    """Two callers with different spin-up lengths never share (or depend on the order of)
    a cached state, and no spin-up runs past t_max."""
    kw = dict(cache_dir=tmp_path, progress=False, t_min=0.0, chunk_time=1.0)
    _, short, _ = developed_states(small_cfg, [110.0], t_max=0.4, **kw)
    _, longer, _ = developed_states(small_cfg, [110.0], t_max=1.0, **kw)
    assert short[0].shape == (4, 2) and longer[0].shape == (10, 2)
    np.testing.assert_array_equal(longer[0][:4], short[0])  # the same start, run further
    _, again, _ = developed_states(small_cfg, [110.0], t_max=0.4, **kw)
    np.testing.assert_array_equal(again[0], short[0])
    assert len(list(tmp_path.glob("developed_*.npz"))) == 2
    with pytest.raises(ConfigError, match="t_min <= t_max"):
        developed_states(small_cfg, [110.0], t_min=5.0, t_max=1.0, cache_dir=tmp_path)
