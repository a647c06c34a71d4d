import dataclasses
import json

import jax
import numpy as np
import pytest

from jaxfml import presets
from jaxfml.cfd import ConfigError
from jaxfml.cfd.config import QOI_DT
from jaxfml.data import DataConfig, generate, load_dataset
from jaxfml.data.excitation import PAPER, Excitation, _band_noise, draw, parse_mixture
from jaxfml.data.generate import plan

MIXTURE = (Excitation("iid", 0.25), Excitation("hold", 0.25, hold_max=1.0),
           Excitation("band", 0.25), Excitation("feedback", 0.25, delay_max=0.5))


def test_paper_mixture_keeps_keys_and_draws():
    """The default excitation reproduces data sets made before mixtures existed: no new
    field in the record, the first release's uniform draw."""
    cfg = presets.data_config("quick", "fml1")
    assert cfg.excitation == PAPER and "excitation" not in cfg.to_dict()
    assert DataConfig.from_dict(cfg.to_dict()) == cfg
    key = jax.random.PRNGKey(7)
    _, sig = draw(PAPER, key, 50)
    np.testing.assert_array_equal(sig.offset, np.asarray(
        jax.random.uniform(key, (50,), minval=-1.0, maxval=1.0), np.float32))
    mixed = dataclasses.replace(cfg, excitation=MIXTURE)
    assert mixed.family_key() != cfg.family_key()
    assert DataConfig.from_dict(mixed.to_dict()) == mixed


def test_families_have_their_shapes():
    n = 400
    kinds = {}
    for j in range(200):
        kind, sig = draw(MIXTURE, jax.random.PRNGKey(j), n)
        kinds[kind] = kinds.get(kind, 0) + 1
        assert sig.offset.shape == (n,) and sig.offset.dtype == np.float32
        if kind == "hold":
            runs = np.diff(np.flatnonzero(np.diff(sig.offset) != 0))
            assert runs.max() <= 10 and np.abs(sig.offset).max() <= 1.0
        if kind == "feedback":
            assert 0.0 <= sig.gain <= 2.0 and 0 <= sig.delay <= 5 and sig.smooth == 0.5
        else:
            assert sig.open_loop and np.abs(sig.offset).max() <= 1.0
    # Each family drawn about a quarter of the time (binomial sd of 200 draws: 6).
    assert set(kinds) == {"iid", "hold", "band", "feedback"}
    assert all(25 <= c <= 75 for c in kinds.values()), kinds


def test_band_noise_lies_in_its_band():
    x = _band_noise(jax.random.PRNGKey(3), 1000, (0.15, 0.3))
    power = np.abs(np.fft.rfft(x)) ** 2
    freq = np.fft.rfftfreq(1000, QOI_DT)
    inside = (freq >= 0.15) & (freq <= 0.3)
    assert power[~inside].sum() < 1e-12 * power[inside].sum()
    np.testing.assert_allclose(np.sqrt(np.mean(x**2)), 1.0, rtol=1e-9)


def test_bad_excitations_are_refused():
    for bad in (dict(kind="chirp"), dict(weight=0.0), dict(hold_max=0.05),
                dict(band=(0.3, 0.2)), dict(band=(0.1, 6.0)), dict(amplitude=(0.0, 1.0)),
                dict(delay_max=0.25), dict(noise=-1.0), dict(gain=(2.0, 1.0))):
        with pytest.raises(ConfigError):
            Excitation(**bad)
    with pytest.raises(ConfigError):
        parse_mixture("iid:x")
    with pytest.raises(ConfigError):
        DataConfig(cfd=presets.cfd_config("tiny"), re_range=(120.0, 120.0), excitation=())
    assert parse_mixture("iid:0.5, feedback") == (Excitation("iid", 0.5),
                                                   Excitation("feedback", 1.0))


def test_optimal_replays_its_forcing(tmp_path):
    """The ``optimal`` family replays u* cyclically, scaled and with noise, clipped; the
    forcing is in the config's key, and other families' keys do not change."""
    u_star = np.linspace(-1.0, 1.0, 7).astype(np.float32)
    exact = Excitation("optimal", signal=tuple(float(v) for v in u_star), amplitude=(1.0, 1.0),
                       noise=0.0)
    kind, sig = draw((exact,), jax.random.PRNGKey(0), 17)
    assert kind == "optimal" and sig.open_loop
    np.testing.assert_array_equal(sig.offset, np.concatenate([u_star, u_star, u_star[:3]]))
    noisy = dataclasses.replace(exact, amplitude=(0.5, 0.5), noise=0.3)
    _, sig = draw((noisy,), jax.random.PRNGKey(1), 700)
    resid = sig.offset - 0.5 * np.resize(u_star, 700)
    assert np.abs(sig.offset).max() <= 1.0
    np.testing.assert_allclose(resid.std(), 0.3, rtol=0.1)
    assert abs(resid.mean()) < 0.05
    cfg = DataConfig(cfd=presets.cfd_config("tiny"), re_range=(120.0, 120.0),
                     excitation=(Excitation("iid"), exact))
    assert DataConfig.from_dict(cfg.to_dict()) == cfg
    other = dataclasses.replace(cfg, excitation=(Excitation("iid"), dataclasses.replace(
        exact, signal=exact.signal[::-1])))
    assert other.key() != cfg.key() and exact.label != other.excitation[1].label
    assert all("signal" not in e.to_dict() for e in MIXTURE)
    mixed = parse_mixture("iid:0.5,optimal:0.5", forcings=[u_star, -u_star])
    assert [(e.kind, e.weight) for e in mixed] == [("iid", 0.5), ("optimal", 0.25),
                                                    ("optimal", 0.25)]
    for bad in (dict(kind="optimal"), dict(kind="iid", signal=(0.5,)),
                dict(kind="optimal", signal=(1.5,)), dict(kind="optimal", signal=(float("nan"),))):
        with pytest.raises(ConfigError):
            Excitation(**bad)


def test_read_forcing_checks_its_file(tmp_path):
    from jaxfml.control.optimal import read_forcing
    from jaxfml.errors import RunFileError

    (tmp_path / "optimal.json").write_text(json.dumps({"u": [0.1, -0.2, 0.3]}))
    np.testing.assert_allclose(read_forcing(tmp_path), [0.1, -0.2, 0.3], rtol=1e-6)
    for text in ("{", json.dumps({"cd": [1.0]}), json.dumps({"u": [2.0]}), json.dumps({"u": []})):
        (tmp_path / "bad.json").write_text(text)
        with pytest.raises(RunFileError):
            read_forcing(tmp_path / "bad.json")


def test_feedback_data_follow_their_law_and_resume(tmp_path):
    """A chunk with feedback members runs every member through the closed-loop law: the
    recorded controls satisfy it given the recorded lift, and open-loop members get exactly
    their planned signal."""
    cfg = dataclasses.replace(presets.data_config("tiny", "fml1"), excitation=MIXTURE,
                              n_sim=4, chunk=4)
    out = generate(cfg, tmp_path / "ds", cache_dir=tmp_path / "cache", progress=False)
    ds = load_dataset(out, expect=cfg)
    assert np.all(np.isfinite(ds.V)) and np.abs(ds.u).max() <= 1.0
    kinds = []
    for j in range(4):
        _, k, sig = plan(cfg, j)
        kinds.append(sig.open_loop)
        if sig.open_loop:
            np.testing.assert_array_equal(ds.u[j], sig.offset)
            continue
        cl = ds.V[j, :, 1]
        prev = np.concatenate([[0.0], ds.u[j, :-1]])
        # C_L(t_{n-d}); before the start of control it comes from the uncontrolled run,
        # so only n >= d is checked here.
        n = np.arange(sig.delay, cfg.n_step)
        law = sig.smooth * prev[n] + (1 - sig.smooth) * np.clip(
            sig.offset[n] - sig.gain * cl[n - sig.delay], -1, 1)
        np.testing.assert_allclose(ds.u[j, n], law, atol=1e-5)
    again = generate(cfg, tmp_path / "ds", cache_dir=tmp_path / "cache", progress=False)
    np.testing.assert_array_equal(load_dataset(again, expect=cfg).u, ds.u)
    assert not all(kinds), "seed gives no feedback member; pick another"
