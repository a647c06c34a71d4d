import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxfml.cfd import make_trajectory
from jaxfml.cfd.batching import CPU_CHUNK_CELLS, chunk_members, vmap_members


def test_chunk_members_holds_at_most_the_limit_in_powers_of_two():
    # 450,000 cells: the default mesh (394 x 258) takes 4 members, the quick mesh
    # (196 x 128) 16, the uniform 600 x 400 mesh 1, and so does a mesh above the limit.
    assert CPU_CHUNK_CELLS == 450_000
    assert chunk_members(394 * 258, "cpu") == 4
    assert chunk_members(196 * 128, "cpu") == 16
    assert chunk_members(600 * 400, "cpu") == 1
    assert chunk_members(1_000_000, "cpu") == 1
    assert chunk_members(100, "cpu", chunk_cells=300) == 2
    assert chunk_members(394 * 258, "gpu") is None
    with pytest.raises(ValueError, match="positive"):
        chunk_members(0, "cpu")


def _batch(state, n):
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), state)


def test_chunked_batch_repeats_single_runs_and_one_chunk_is_the_vmap(small_cfg, warm_state):
    """Five members in chunks of two (two chunks and a remainder of one) give each member's
    single run; a limit that holds the whole batch gives jax.vmap's result to the bit."""
    cells = small_cfg.cells
    traj = make_trajectory(small_cfg)
    res = jnp.asarray([100.0, 110.0, 120.0, 135.0, 150.0], jnp.float32)
    controls = jnp.asarray(np.linspace(-0.8, 0.8, 5 * 4).reshape(5, 4), jnp.float32)
    states = _batch(warm_state, 5)
    assert chunk_members(cells, chunk_cells=2 * cells + 1) == 2
    chunked = jax.jit(vmap_members(traj, cells, chunk_cells=2 * cells + 1))
    _, got = chunked(states, controls, res)
    for i in range(5):
        _, one = jax.jit(traj)(warm_state, controls[i], res[i])
        np.testing.assert_allclose(np.asarray(got.cd[i]), np.asarray(one.cd), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(got.cl[i]), np.asarray(one.cl), atol=1e-5)
    whole = jax.jit(vmap_members(traj, cells, chunk_cells=8 * cells))(states, controls, res)[1]
    plain = jax.jit(jax.vmap(traj))(states, controls, res)[1]
    np.testing.assert_array_equal(np.asarray(whole.cd), np.asarray(plain.cd))
    # Distinct members: the chunks are not one member repeated.
    assert float(np.ptp(np.asarray(got.cd[:, -1]))) > 1e-3


def test_shared_arguments_and_bad_axes(small_cfg, warm_state):
    cells = small_cfg.cells
    traj = make_trajectory(small_cfg)
    res = jnp.asarray([100.0, 125.0, 150.0], jnp.float32)
    controls = jnp.full((3,), 0.5, jnp.float32)
    shared = vmap_members(traj, cells, in_axes=(None, None, 0), chunk_cells=cells)
    fn = jax.jit(shared)
    _, got = fn(warm_state, controls, res)
    before = fn._cache_size()
    fn(warm_state, controls * 0.5, res + 1.0)
    assert fn._cache_size() == before  # a second call with new values reuses the program
    _, ref = jax.jit(jax.vmap(traj, in_axes=(None, None, 0)))(warm_state, controls, res)
    np.testing.assert_allclose(np.asarray(got.cd), np.asarray(ref.cd), rtol=1e-5)
    with pytest.raises(ValueError, match="in_axes"):
        vmap_members(traj, cells, in_axes=(0, 1, 0))(warm_state, controls, res)
    with pytest.raises(ValueError, match="mapped argument"):
        vmap_members(traj, cells, in_axes=None)(warm_state, controls, res)
