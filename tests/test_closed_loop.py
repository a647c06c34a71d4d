import jax
import jax.numpy as jnp
import numpy as np

from jaxfml import presets
from jaxfml.closed_loop import run_closed_loop, summarize
from jaxfml.control.controllers import mpc_controller, ppo_controller, zero_controller
from jaxfml.control.env import EnvState
from jaxfml.control.mpc import MPCConfig
from jaxfml.control.ppo import ActorCritic, make_policy
from jaxfml.fml.model import FMLConfig, Normalizer, make_model

CFD = presets.cfd_config("tiny")
KW = dict(t_end=0.5, cache_dir=None, progress=False)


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
