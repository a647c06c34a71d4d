"""Batches of flow states: ``jax.vmap`` over the members, in cache-sized chunks on a CPU.

A vmapped step streams every member's fields through each stencil pass together. On a
CPU, eight states of the default mesh (8 x 101,652 cells, several fields each) no longer
fit the caches, and one vmap over the eight costs more than eight single runs; a loop over
the members (``lax.map``) loses the vectorised pressure solve instead. A loop over chunks
that are each one vmap keeps both. ``benchmarks/cfd_throughput.py`` (README
"Performance", a 2-core CPU) times a batch of eight each way: on the default mesh chunks
of four (406,608 cells a chunk) cost 6.8-7.3 single runs, chunks of two 7.3, one vmap
8.1-8.3 and the loop 8.0-8.1; on the uniform 20 cells/D mesh chunks of two (480,000
cells) cost 9.0-9.2 against 8.5-8.9 for the loop; on the 25,088-cell ``quick`` mesh one
vmap over eight is the cheapest (5.4-5.9; chunks of four 5.8).
:data:`CPU_CHUNK_CELLS` lies between the chunk that paid and the one that did not. On an
accelerator a batch is always one vmap.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax

#: The most mesh cells (members x cells per member) one vmapped chunk of a batch holds on
#: a CPU; see the module docstring for the timings behind it.
CPU_CHUNK_CELLS = 450_000


def chunk_members(cells: int, backend: str | None = None,
                  chunk_cells: int = CPU_CHUNK_CELLS) -> int | None:
    """Members per vmapped chunk for a mesh of ``cells`` cells: on a CPU the largest power
    of two whose chunk holds at most ``chunk_cells`` cells (at least 1), so that chunks
    divide the usual power-of-two batches; ``None`` (no limit) on an accelerator.

    Args:
      cells: cells of one member's mesh.
      backend: ``jax.default_backend()`` when ``None``.
      chunk_cells: the CPU limit, :data:`CPU_CHUNK_CELLS` unless given.
    """
    if cells < 1 or chunk_cells < 1:
        raise ValueError(f"cells and chunk_cells must be positive, got {cells}, {chunk_cells}")
    if (backend or jax.default_backend()) != "cpu":
        return None
    n = max(1, chunk_cells // cells)
    return 1 << (n.bit_length() - 1)


def vmap_members(fn: Callable, cells: int, in_axes: int | None | Sequence = 0,
                 chunk_cells: int = CPU_CHUNK_CELLS) -> Callable:
    """``jax.vmap(fn, in_axes)`` over the leading axis of the mapped arguments, run as a
    loop over vmapped chunks (``lax.map`` with ``batch_size``) when the batch holds more
    members than :func:`chunk_members` allows; the chunk is chosen when ``fn`` is traced.

    A batch that fits one chunk is the plain vmap, so its results are the vmap's to the
    bit; a chunked batch rounds as vmapped batches do (not to the bit like single runs).

    Args:
      fn: the function of one member.
      cells: cells of one member's mesh.
      in_axes: 0 (every argument mapped) or one entry per positional argument, each 0 or
        ``None`` (shared by all members).
      chunk_cells: the CPU limit of :func:`chunk_members`.
    """
    vfn = jax.vmap(fn, in_axes=in_axes)

    def batched(*args):
        axes = (in_axes,) * len(args) if in_axes is None or isinstance(in_axes, int) \
            else tuple(in_axes)
        if len(axes) != len(args) or any(a not in (0, None) for a in axes):
            raise ValueError(f"in_axes must be 0 or None per argument, got {in_axes}")
        mapped = [i for i, a in enumerate(axes) if a == 0]
        if not mapped:
            raise ValueError("vmap_members needs at least one mapped argument")
        size = jax.tree_util.tree_leaves(args[mapped[0]])[0].shape[0]
        chunk = chunk_members(cells, chunk_cells=chunk_cells)
        if chunk is None or size <= chunk:
            return vfn(*args)

        def one(xs):
            full = list(args)
            for i, x in zip(mapped, xs, strict=True):
                full[i] = x
            return fn(*full)

        return jax.lax.map(one, tuple(args[i] for i in mapped), batch_size=chunk)

    return batched
