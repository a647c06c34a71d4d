"""Worker processes pinned to one core each (jaxfml.workers)."""

import os

import pytest

from jaxfml.errors import ConfigError, DivergenceError
from jaxfml.workers import cpu_cores, pinned_map

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_getaffinity"),
                                reason="the platform cannot pin processes")


def _setup(offset):
    return offset


def _where(state, item):
    return state + item, sorted(os.sched_getaffinity(0))


def _fail(state, item):
    raise ConfigError(f"item {item} refused")


def _bad_setup(offset):
    raise ConfigError("no model here")


def _diverge(state, item):
    raise DivergenceError(f"run {item} diverged", time=12.3, saved=None)


def test_each_worker_runs_on_one_core_of_its_own_and_every_item_comes_back():
    cores = cpu_cores()
    got = dict(pinned_map(_where, [1, 2, 3, 4], _setup, (10,), workers=2))
    assert sorted(got) == [0, 1, 2, 3]
    assert [got[i][0] for i in range(4)] == [11, 12, 13, 14]  # setup ran in each worker
    pins = {tuple(v[1]) for v in got.values()}
    assert all(len(p) == 1 for p in pins) and {p[0] for p in pins} <= set(cores)
    assert len(pins) <= min(2, len(cores))


def test_an_error_in_a_worker_is_raised_in_the_caller():
    with pytest.raises(ConfigError, match="item 7 refused"):
        list(pinned_map(_fail, [7], _setup, (0,), workers=1))


def test_a_diverging_run_in_a_worker_arrives_with_its_time():
    with pytest.raises(DivergenceError, match="run 3 diverged") as info:
        list(pinned_map(_diverge, [3], _setup, (0,), workers=1))
    assert info.value.time == 12.3 and info.value.saved is None


def test_a_worker_that_cannot_start_breaks_the_pool_instead_of_hanging_it():
    from concurrent.futures.process import BrokenProcessPool

    with pytest.raises(BrokenProcessPool):
        list(pinned_map(_where, [1, 2], _bad_setup, (0,), workers=2))
