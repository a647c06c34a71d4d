import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfml import presets
from jaxfml.cfd import ConfigError
from jaxfml.closed_loop import load_run, run_closed_loop, run_comparison, summarize
from jaxfml.control.controllers import mpc_controller, ppo_controller, zero_controller
from jaxfml.control.env import EnvState
from jaxfml.control.mpc import MPCConfig
from jaxfml.control.ppo import ActorCritic, make_policy
from jaxfml.errors import RunFileError
from jaxfml.fml.model import FMLConfig, Normalizer, make_model

CFD = presets.cfd_config("tiny")
KW = dict(t_end=0.5, cache_dir=None, progress=False, spin_up=presets.spin_up_kwargs("tiny"))


def _model():
    model = make_model(FMLConfig(n_m=3, hidden=(8,)))
    norm = Normalizer(jnp.asarray([1.4, 0.0]), jnp.asarray([0.05, 0.5]), jnp.float32(0.0),
                      jnp.float32(0.58), jnp.asarray([0.01, 0.2]))
    return model, model.init(jax.random.PRNGKey(0)), norm


def test_closed_loop_runs_with_each_controller(tmp_path):
    model, params, norm = _model()
    net = ActorCritic((16,), -0.5)
    pparams = net.init(jax.random.PRNGKey(1), jnp.zeros(11))
    policy = make_policy(net, np.zeros(11, np.float32), np.ones(11, np.float32))
    kw = dict(KW, cache_dir=tmp_path)
    base = run_closed_loop(CFD, 120.0, *zero_controller()[:1], None, 3, **kw)
    ctrl, plan = ppo_controller(policy, 3)
    ppo = run_closed_loop(CFD, 120.0, ctrl, pparams, 3, plan0=plan, **kw)
    ctrl, plan = mpc_controller(model, MPCConfig(iters=3))
    mpc = run_closed_loop(CFD, 120.0, ctrl, (params, norm), 3, plan0=plan, **kw)
    for r in (base, ppo, mpc):
        assert r.cd.shape == (5,) and np.all(np.isfinite(r.cd)) and np.all(r.cd > 0)
        assert np.all(np.abs(r.u) <= 1.0)
    assert np.all(base.u == 0.0) and np.any(mpc.u != 0.0)
    row = summarize(mpc, base, last=0.5)
    assert {"drag_reduction_pct", "latency_ratio", "controller_p50_ms"} <= set(row)


def test_controller_sees_only_the_qoi_history(tmp_path):
    """Every array handed to the controller is a QoI/control history, never a field."""
    seen = []

    def spy(cp, q, plan):
        seen.append(q)
        return jnp.float32(0.1), plan

    run_closed_loop(CFD, 120.0, spy, None, 3, **dict(KW, cache_dir=tmp_path))
    assert seen and all(type(q) is EnvState for q in seen)
    shapes = {x.shape for q in seen for x in jax.tree_util.tree_leaves(q)}
    assert shapes <= {(50, 2), (3,), ()}
    assert CFD.shape not in shapes


def test_comparison_resumes_and_refuses_another_setup(tmp_path):
    """A finished run is loaded, not rerun; a stored run of another setup is refused."""
    model, params, norm = _model()
    ctrl, plan = mpc_controller(model, MPCConfig(iters=3))
    kw = dict(t_end=0.4, cache_dir=tmp_path, progress=False, spin_up=presets.spin_up_kwargs("tiny"))
    out = tmp_path / "cmp"
    first = run_comparison(CFD, 120.0, {"mpc": (ctrl, plan, (params, norm))}, 3, out, **kw)
    stamp = (out / "mpc.npz").stat().st_mtime_ns
    again = run_comparison(CFD, 120.0, {"mpc": (ctrl, plan, (params, norm))}, 3, out, **kw)
    assert (out / "mpc.npz").stat().st_mtime_ns == stamp and again == first
    res = load_run(out / "baseline.npz")
    assert res.snap_t.tolist() == pytest.approx([0.2, 0.4])
    assert res.snap_w.shape == (2, res.snap_x.size, res.snap_y.size)
    # Vorticity of the developed wake: antisymmetric shear layers of order 1/h at the body.
    assert np.abs(res.snap_w).max() > 1.0 and np.all(np.isfinite(res.snap_w))
    with pytest.raises(RunFileError, match="another setup"):
        run_comparison(CFD, 120.0, {"mpc": (ctrl, plan, (params, norm))}, 3, out,
                       **dict(kw, t_end=0.3))
    (out / "mpc.npz").write_bytes(b"truncated")
    with pytest.raises(RunFileError, match="cannot read"):
        load_run(out / "mpc.npz")


def test_report_tables_and_figures_from_the_run_folder(tmp_path):
    from jaxfml.report import case_folder, write_report

    model, params, norm = _model()
    ctrl, plan = mpc_controller(model, MPCConfig(iters=3))
    kw = dict(t_end=0.4, cache_dir=tmp_path, progress=False, spin_up=presets.spin_up_kwargs("tiny"))
    for re in (110.0, 140.0):
        run_comparison(CFD, re, {"mpc": (ctrl, plan, (params, norm))}, 3,
                       case_folder(tmp_path / "runs", re), **kw)
    text = write_report(tmp_path / "runs").read_text()
    rows = [line for line in text.splitlines() if line.startswith("| 1")]
    assert len(rows) == 4 and all("| 8 |" in r for r in rows)
    for name in ("type2.png", "re110/closed_loop.png", "re140/vorticity.png"):
        assert (tmp_path / "runs" / name).stat().st_size > 10_000
    with pytest.raises(RunFileError, match="no closed-loop results"):
        write_report(tmp_path / "empty")


def test_a_nan_control_is_refused_before_it_reaches_the_jets(tmp_path):
    def broken(cp, q, plan):
        return jnp.where(q.t >= 2, jnp.nan, 0.2).astype(jnp.float32), plan

    with pytest.raises(ConfigError, match=r"u = nan at t = 0\.2"):
        run_closed_loop(CFD, 120.0, broken, None, 3, **dict(KW, cache_dir=tmp_path))


def test_later_start_phase_continues_the_same_uncontrolled_flow(tmp_path):
    """A start ``phase`` later is the developed flow run on uncontrolled: its baseline is the
    phase-0 baseline shifted by that many intervals; the report averages over the starts."""
    import json

    from jaxfml.report import case_folder, write_report

    kw = dict(KW, t_end=0.6, cache_dir=tmp_path)
    zero = zero_controller()[0]
    first = run_closed_loop(CFD, 120.0, zero, None, 3, **kw)
    later = run_closed_loop(CFD, 120.0, zero, None, 3, phase=0.2, **kw)
    np.testing.assert_allclose(later.cd[:4], first.cd[2:], rtol=1e-5)
    np.testing.assert_allclose(later.t, first.t)  # times count from the start of control
    with pytest.raises(ConfigError, match="phase"):
        run_closed_loop(CFD, 120.0, zero, None, 3, phase=-1.0, **kw)
    const = (lambda cp, q, plan: (jnp.float32(0.5), plan), jnp.zeros(1), None)
    root = tmp_path / "runs"
    for phase in (0.0, 0.3):
        run_comparison(CFD, 120.0, {"constant": const}, 3, case_folder(root, 120.0, phase),
                       phase=phase, **dict(kw, t_end=0.4))
    text = write_report(root).read_text()
    stats = json.loads((root / "phases.json").read_text())
    reds = [json.loads((case_folder(root, 120.0, p) / "results.json").read_text())["runs"]
            ["constant"]["drag_reduction_pct"] for p in (0.0, 0.3)]
    assert stats[0]["phases"] == 2
    assert stats[0]["reduction_mean"] == pytest.approx(np.mean(reds))
    assert stats[0]["reduction_min"] == pytest.approx(min(reds))
    assert "Over the start phases" in text and "| +0.3 |" in text
    # A folder of later starts only is summarised by its earliest one, not left empty.
    later_only = tmp_path / "later"
    run_comparison(CFD, 120.0, {"constant": const}, 3, case_folder(later_only, 120.0, 0.3),
                   phase=0.3, **dict(kw, t_end=0.4))
    write_report(later_only)
    summary = json.loads((later_only / "summary.json").read_text())
    assert summary["120"]["start_phase"] == 0.3
    assert summary["120"]["constant"]["drag_reduction_pct"] == pytest.approx(reds[1])
    assert (case_folder(later_only, 120.0, 0.3) / "closed_loop.png").exists()


def test_controlled_runs_record_the_applied_law_noise_and_phase(tmp_path):
    """Batched closed-loop runs with the controller inside the scan: the recorded u is the
    lift law on the recorded C_L (smoothed on the applied u) plus the member's noise, and
    a member started later continues the same uncontrolled flow first."""
    from jaxfml.closed_loop import controlled_runs
    from jaxfml.control.controllers import make_set

    ctrl, plan0, gains = make_set(["lift_p"], baseline_settings={"lift_p": [-2.0, 0.0]})["lift_p"]
    n = 5
    noise = np.zeros((2, n), np.float32)
    noise[1] = [0.3, -0.4, 0.2, 0.0, 0.5]
    got = controlled_runs(CFD, ctrl, plan0, gains, 3, [120.0, 120.0], [0, 2], noise,
                          cache_dir=tmp_path, spin_up=KW["spin_up"])
    V, u = got["V"], got["u"]
    assert V.shape == (2, n + 1, 2) and u.shape == (2, n) and got["keep"].tolist() == [0, 1]
    for i in range(2):
        prev = 0.0
        for k in range(n):
            want = np.clip(0.5 * prev + 0.5 * np.clip(-2.0 * V[i, k, 1], -1, 1), -1, 1)
            assert u[i, k] == pytest.approx(np.clip(want + noise[i, k], -1, 1), abs=1e-5)
            prev = u[i, k]
    zero = run_closed_loop(CFD, 120.0, zero_controller()[0], None, 3,
                           **dict(KW, t_end=0.2, cache_dir=tmp_path))
    np.testing.assert_allclose(V[1, 0], [zero.cd[1], zero.cl[1]], rtol=1e-5)


def test_a_run_is_judged_by_its_own_record_not_the_intervals_its_batch_runs_past_it(tmp_path):
    """A controller that answers NaN from the third interval on: the member whose record
    ends before that is kept (its flow breaks only after its end), the one still recording
    is left out as diverged."""
    import jax.numpy as jnp

    from jaxfml.closed_loop import controlled_runs

    def breaks_late(cp, q, plan):
        return jnp.where(q.t >= 2, jnp.nan, 0.0).astype(q.v_window.dtype), plan

    got = controlled_runs(CFD, breaks_late, jnp.zeros(1), None, 3, [120.0, 120.0], [0, 2],
                          np.zeros((2, 2), np.float32), cache_dir=tmp_path,
                          spin_up=KW["spin_up"])
    assert got["keep"].tolist() == [0] and got["failed"].tolist() == [1]
    assert got["V"].shape == (1, 3, 2) and np.all(np.isfinite(got["V"]))


def test_a_stored_run_follows_its_models_by_content_not_folder(tmp_path):
    from jaxfml.closed_loop import LoopResult, save_run

    res = LoopResult(*(np.zeros(3, np.float32) for _ in LoopResult._fields))
    setup = {"fml_dir": "runs/a", "fml_digest": "d1", "ppo_dir": "runs/p", "ppo_digest": "p1",
             "t_end": 20.0}
    save_run(tmp_path / "run.npz", res, setup)
    moved = {**setup, "fml_dir": "assets/a", "ppo_dir": "assets/p"}
    np.testing.assert_array_equal(load_run(tmp_path / "run.npz", moved).cd, res.cd)
    for other, named in (({**moved, "fml_digest": "d2"}, "fml_digest, fml_dir"),
                         ({**setup, "ppo_digest": "p2"}, "ppo_digest"),
                         ({**setup, "t_end": 40.0}, "t_end")):
        with pytest.raises(RunFileError, match=f"differs in {named}\\)"):
            load_run(tmp_path / "run.npz", other)
