"""Independent CFD cases on worker processes, one CPU core each.

On a CPU the solver's small arrays (25,000 cells for ``quick``) gain nothing from XLA's
threads: one run on one pinned core takes 6.5-6.8 ms per 0.1 time units where the same run
spread over both cores of this project's 2-core machine takes 8.2 ms, and a vmapped batch
of 8 costs 9.1 ms per member (README, "Throughput"). Cases that do not depend on each other
(the closed-loop comparisons of several Re or start phases) therefore run fastest as one
process per core, each pinned before JAX starts, so that XLA sizes its thread pool to that
one core. :func:`pinned_map` does that with a ``spawn`` pool (a fork would copy a parent's
live XLA runtime); on a GPU, or with one worker, callers run their cases in-process instead.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
from typing import Callable, Iterator, Sequence

_STATE = None
"""What the worker's ``setup`` built (once per process)."""


def cpu_cores() -> list[int]:
    """The cores this process may run on (one per worker); all of them by count where the
    platform cannot pin."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def _init(cores, payload: bytes) -> None:
    """Pins this worker to one core of ``cores`` (a queue), then builds its state from
    ``payload``, the pickled (setup, setup_args): unpickling it imports the modules they
    come from, and with them JAX, which must come after the pin."""
    global _STATE
    core = cores.get()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {core})
    setup, setup_args = pickle.loads(payload)
    _STATE = setup(*setup_args)


def _call(job):
    fn, index, item = job
    return index, fn(_STATE, item)


def pinned_map(fn: Callable, items: Sequence, setup: Callable, setup_args: tuple,
               workers: int) -> Iterator[tuple[int, object]]:
    """Runs ``fn(state, item)`` for every item on ``workers`` processes, each pinned to its
    own core, where ``state = setup(*setup_args)`` is built once per worker.

    ``fn`` and ``setup`` must be module-level functions and the items and arguments
    picklable. Items are handed out one at a time in the order given (put the longest
    first), so the workers stay busy until the last one.

    Yields:
      (index into ``items``, result) as each item finishes. An exception in a worker is
      raised here, in the caller, after the other workers are stopped.
    """
    ctx = mp.get_context("spawn")
    mine = cpu_cores()[:max(1, workers)]
    cores = ctx.Queue()
    for c in mine:
        cores.put(c)
    workers = len(mine)
    payload = pickle.dumps((setup, setup_args))
    with ctx.Pool(workers, initializer=_init, initargs=(cores, payload)) as pool:
        yield from pool.imap_unordered(_call, [(fn, i, it) for i, it in enumerate(items)])
