"""Independent CFD work on worker processes, one CPU core each.

On a CPU the solver's small arrays (25,088 cells on the ``quick`` mesh) gain nothing from
XLA's threads: one run pinned to one core is faster than the same run spread over both
cores of a 2-core machine, and a vmapped batch costs more per member than a single run
(``benchmarks/cfd_workers.py``, README "Performance"). Work that does not depend on itself
(data chunks, refinement runs, closed-loop comparisons) therefore runs fastest as one
process per core, each pinned before JAX starts, so that XLA sizes its thread pool to that
one core. :func:`pinned_map` does that with a ``spawn`` pool (a fork would copy the
parent's live XLA runtime); with one worker, callers run their work in-process instead.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Callable, Iterator, Sequence

from jaxfml.errors import ConfigError

_STATE = None
"""What the worker's ``setup`` built (once per process)."""


def cpu_cores() -> list[int]:
    """The cores this process may run on (one per worker); all of them by count where the
    platform cannot pin."""
    if hasattr(os, "sched_getaffinity"):
        return sorted(os.sched_getaffinity(0))
    return list(range(os.cpu_count() or 1))


def worker_count(requested: int, items: int) -> int:
    """The workers :func:`pinned_map` starts for ``items`` items: at most one per core and
    per item."""
    return max(1, min(requested, len(cpu_cores()), items))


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


def _call(fn: Callable, item):
    return fn(_STATE, item)


def pinned_map(fn: Callable, items: Sequence, setup: Callable, setup_args: tuple,
               workers: int) -> Iterator[tuple[int, object]]:
    """Runs ``fn(state, item)`` for every item on :func:`worker_count` processes, each
    pinned to its own core, where ``state = setup(*setup_args)`` is built once per worker.

    ``fn`` and ``setup`` must be module-level functions and the items and arguments
    picklable. Items are handed out in the order given (put the longest first), so the
    workers stay busy until the last one.

    Yields:
      (index into ``items``, result) as each item finishes.

    Raises:
      ConfigError: JAX does not run on the CPU (an accelerator runs batches instead).
      Whatever ``fn`` or ``setup`` raised in a worker, here in the caller, once the
      items not yet started are cancelled; ``BrokenProcessPool`` when a worker died.
    """
    import jax

    if jax.default_backend() != "cpu":
        raise ConfigError(f"worker processes run on the CPU only (JAX runs on "
                          f"{jax.default_backend()}); use one worker")
    workers = worker_count(workers, len(items))
    ctx = mp.get_context("spawn")
    cores = ctx.Queue()
    for c in cpu_cores()[:workers]:
        cores.put(c)
    payload = pickle.dumps((setup, setup_args))
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init,
                             initargs=(cores, payload)) as pool:
        pending = {pool.submit(_call, fn, item): i for i, item in enumerate(items)}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for f in done:
                    yield pending.pop(f), f.result()
        finally:
            for f in pending:
                f.cancel()
