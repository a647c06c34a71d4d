"""The CFD as an environment: the same physics as the solver, Gymnasium's API, exact
restarts and PPO on a batch of CFD environments."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfml import presets
from jaxfml.cfd.solver import make_interval
from jaxfml.control.cfd_env import (
    RABAULT_PROBES,
    cfd_env_params,
    load_state,
    make_cfd_env,
    save_state,
)
from jaxfml.control.cost import WINDOW, cost
from jaxfml.errors import ConfigError

CFD = presets.cfd_config("tiny")
SPIN = presets.spin_up_kwargs("tiny")


@pytest.fixture(scope="module")
def params(tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    return cfd_env_params(CFD, [110.0, 140.0], phases=(0.0, 0.3), cache_dir=cache,
                          spin_up=SPIN), cache


def test_a_step_is_one_solver_interval_with_the_controllers_reward(params):
    p, _ = params
    env = make_cfd_env(CFD, 4)
    assert p.re.tolist() == [110.0, 110.0, 140.0, 140.0]
    s = env.reset(p, jax.random.PRNGKey(3))
    s1, r, done = jax.jit(env.step)(p, s, jnp.float32(0.6))
    u = 0.5 * 0.0 + 0.5 * 0.6  # the action smoothing from rest
    flow, sample = jax.jit(make_interval(CFD))(s.flow, jnp.float32(u), s.re)
    assert float(s1.qoi.u_window[-1]) == pytest.approx(u)
    np.testing.assert_allclose(s1.qoi.v_window[-1], [sample.cd, sample.cl], rtol=1e-6)
    assert float(r) == pytest.approx(-float(cost(s1.qoi.v_window[-WINDOW:])), rel=1e-6)
    assert not bool(done) and int(s1.qoi.t) == 1
    # The start history is the flow's own: the window ends with the state's last sample.
    i = int(np.nonzero(np.asarray(p.re) == float(s.re))[0][0])
    assert float(s.qoi.v_window[-1, 0]) in np.asarray(p.histories[i:i + 2, -1, 0]).tolist()
    # A batch over Re steps every member as it would alone.
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), s,
                                   env.reset(p, jax.random.PRNGKey(9)))
    step_batch = jax.jit(jax.vmap(env.step, in_axes=(None, 0, 0)))
    b1, _, _ = step_batch(p, batch, jnp.asarray([0.6, -0.2]))
    np.testing.assert_allclose(b1.qoi.v_window[0, -1], s1.qoi.v_window[-1], rtol=1e-5)


def test_probes_interpolate_the_pressure_exactly_for_a_linear_field(params):
    p, _ = params
    env = make_cfd_env(CFD, 4, observation="probes")
    s = env.reset(p, jax.random.PRNGKey(0))
    m = CFD.mesh()
    field = 0.3 * m.xc[:, None] - 0.7 * m.yc[None, :]
    flow = s.flow._replace(p=s.flow.p.__class__(jnp.asarray(field, jnp.float32),
                                                 s.flow.p.offset, s.flow.p.grid))
    got = np.asarray(env.observe(s._replace(flow=flow)))
    ref = (CFD.x_range[0] + 0.5, 0.0)
    want = 0.3 * (RABAULT_PROBES[:, 0] - ref[0]) - 0.7 * (RABAULT_PROBES[:, 1] - ref[1])
    assert got.shape == (151,)
    np.testing.assert_allclose(got, want, atol=1e-4)
    with pytest.raises(ConfigError, match="outside"):
        make_cfd_env(CFD, 4, observation="probes", probes=np.asarray([[50.0, 0.0]]))
    with pytest.raises(ConfigError, match="observation"):
        make_cfd_env(CFD, 4, observation="vorticity")


def test_a_restored_episode_continues_exactly(params, tmp_path):
    p, _ = params
    env = make_cfd_env(CFD, 4)
    step = jax.jit(env.step)
    s = env.reset(p, jax.random.PRNGKey(1))
    for a in (0.5, -0.4, 0.9):
        s, _, _ = step(p, s, jnp.float32(a))
    save_state(tmp_path / "episode", s)
    back = load_state(tmp_path / "episode", env.reset(p, jax.random.PRNGKey(2)))
    a, b = step(p, s, jnp.float32(-1.0)), step(p, back, jnp.float32(-1.0))
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_gymnasium_envs_pass_its_checker_and_autoreset(params):
    gymnasium = pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env

    import jaxfml  # noqa: F401  (registers the envs)

    _, cache = params
    kw = dict(preset="tiny", phases=(0.0, 0.3), cache_dir=cache)
    env = gymnasium.make("jaxfml/CylinderJet-v0", re=110.0, render_mode="rgb_array", **kw)
    check_env(env.unwrapped, skip_render_check=False)
    env.reset(seed=0)
    img = env.render()
    assert img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8
    probes = gymnasium.make("jaxfml/CylinderJet-v0", re=110.0, observation="probes", **kw)
    check_env(probes.unwrapped)
    assert probes.observation_space.shape == (151,)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.asarray([np.nan], np.float32))
    venv = gymnasium.make_vec("jaxfml/CylinderJet-v0", num_envs=2,
                              vectorization_mode="vector_entry_point", reynolds=(110.0, 140.0),
                              **kw)
    obs, info = venv.reset(seed=1)
    assert obs.shape == (2, 14) and info["re"].tolist() == [110.0, 140.0]
    for k in range(200):
        obs, r, term, trunc, info = venv.step(np.zeros((2, 1), np.float32))
        assert trunc.all() == (k == 199) and not term.any()
    obs, r, term, trunc, info = venv.step(np.ones((2, 1), np.float32))
    assert r.tolist() == [0.0, 0.0] and not trunc.any()  # the reset step
    assert np.all(info["u"] == 0.0)  # a fresh episode: the action was not applied


def test_ppo_trains_a_few_updates_on_a_batch_of_cfd_envs(params):
    from jaxfml.control.cfd_env import qoi_scaling
    from jaxfml.control.ppo import PPOConfig, make_train

    p, _ = params
    env = make_cfd_env(CFD, 4)
    cfg = PPOConfig(n_envs=2, episodes=4, minibatches=2, hidden=(16, 16))
    shift, scale = qoi_scaling(p.histories, 4)
    train, _ = make_train(env, cfg, shift, scale)
    out = jax.jit(train)(jax.random.PRNGKey(0), p)
    assert out.returns.shape == (cfg.updates,) and np.all(np.isfinite(out.returns))
    # Returns are -J summed over 200 steps of the CFD: about -200 x the mean drag.
    assert np.all((-out.returns > 200 * 1.2) & (-out.returns < 200 * 1.8))
