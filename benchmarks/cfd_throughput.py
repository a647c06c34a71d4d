"""CFD throughput: our IB step (batched over Re) beside jax-cfd's stock periodic step.

Prints ms per solver step, Mcell-steps/s and simulated time units per wall second for
batch sizes 1, 4, 8 over Re on the uniform 20 cells/D mesh (``--quick``: 10 cells/D), and
the stock ``semi_implicit_navier_stokes`` (van Leer convection, FFT pressure, periodic) on
the same grid; then the default stretched mesh (:data:`jaxfml.presets.DEFAULT_GRID`) at
batch 1 and 8. Batches run as the package runs them
(:func:`jaxfml.cfd.batching.vmap_members`: one vmap, or on a CPU a loop over vmapped
chunks of at most 450,000 cells), beside one vmap over all eight (``vmap`` rows), a loop
over the members inside one program (``loop`` rows, ``lax.map``) and chunks of another
size (``chunks`` rows). ``batch8_over_batch1`` is the cost of a batch of 8 over a single
run on the mesh the solver runs on, ``_uniform`` on the uniform one, ``_quick`` on the
``quick`` preset's, with ``_vmap``, ``_loop`` and ``_chunks<k>`` for the alternatives.
Then a measured T = 200 at Re = 300 on the default mesh (the shorter of two runs;
``--quick``: one of T = 2), and the ``quick`` preset's mesh (the family at 26 fine
cells/D) beside the first release's ``quick`` mesh (uniform 14 cells/D, staircase) at
batch 1, and both meshes with the ghost-cell boundary instead of the markers
(``ghost_over_markers_{default,quick}``: the cost of a step of one over the other).
Compile time is reported apart; timings are the best of ``--repeats`` rounds, each round
timing every case once in turn (a drifting machine speed then weighs on every ratio
alike).

    python benchmarks/cfd_throughput.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import time

import jax
import jax.numpy as jnp
import jax_cfd.base as jcfd
import numpy as np
from _report import finish, interleaved_best_times

from jaxfml import presets
from jaxfml.cfd import CylinderConfig, initial_state, make_trajectory
from jaxfml.cfd.batching import chunk_members, vmap_members

BATCHES = (1, 4, 8)


def chunks(size: int):
    """A batching of ``fn`` over the leading axis of every argument by ``lax.map`` in
    vmapped chunks of ``size`` members (1: a loop over the members inside one program),
    the alternatives to the package's choice timed beside it."""
    return lambda fn: (lambda *args: jax.lax.map(lambda xs: fn(*xs), args,
                                                 batch_size=size if size > 1 else None))


loop = chunks(1)


def case_ours(name: str, cfg: CylinderConfig, batch: int, intervals: int,
              batching=None) -> dict:
    """A compiled case of our solver: batch 1 is the plain call; larger batches map the
    trajectory over Re with ``batching`` (``None``: the package's
    :func:`~jaxfml.cfd.batching.vmap_members`; ``jax.vmap`` or :func:`loop`)."""
    if batching is None:
        batching = lambda fn: vmap_members(fn, cfg.cells)
    state = initial_state(cfg, perturb=0.3)
    controls = jnp.zeros((intervals,), jnp.float32)
    re = jnp.float32(300.0)
    traj = jax.jit(make_trajectory(cfg))
    if batch > 1:
        traj = jax.jit(batching(make_trajectory(cfg)))
        state = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), state)
        controls = jnp.zeros((batch, intervals), jnp.float32)
        re = jnp.linspace(cfg.re_min, min(500.0, cfg.re_max), batch).astype(jnp.float32)
    steps = intervals * cfg.substeps
    return _compiled(name, lambda: traj(state, controls, re), cfg.shape, batch, steps,
                     steps * cfg.dt)


def case_stock(cfg: CylinderConfig, steps: int) -> dict:
    grid = jcfd.grids.Grid(cfg.shape, domain=(cfg.x_range, cfg.y_range))
    bc = jcfd.boundaries.periodic_boundary_conditions(2)
    u0 = jcfd.grids.GridVariable(grid.eval_on_mesh(lambda x, y: 1 + 0.1 * jnp.sin(y), (1, .5)),
                                 bc)
    v0 = jcfd.grids.GridVariable(grid.eval_on_mesh(lambda x, y: 0.1 * jnp.sin(x), (.5, 1)), bc)
    step = jcfd.equations.semi_implicit_navier_stokes(density=1.0, viscosity=1 / 300,
                                                       dt=cfg.dt, grid=grid)
    run = jax.jit(jcfd.funcutils.repeated(step, steps))
    return _compiled("jax-cfd stock periodic (van Leer, FFT)", lambda: run((u0, v0)),
                     cfg.shape, 1, steps, steps * cfg.dt)


def _compiled(name, fn, shape, batch, steps, sim_time) -> dict:
    """Runs ``fn`` once (compile time) and keeps it for the timed rounds."""
    t = time.perf_counter()
    jax.block_until_ready(fn())
    return {"name": name, "fn": fn, "shape": shape, "batch": batch, "steps": steps,
            "sim_time": sim_time, "compile_s": time.perf_counter() - t}


def time_t200(cfg: CylinderConfig, t_end: float, repeats: int) -> dict:
    """The shortest of ``repeats`` runs of ``t_end`` at Re = 300 from a sudden start, each
    timed whole (compiled beforehand for that length)."""
    state = initial_state(cfg, perturb=0.3)
    n = int(round(t_end / 0.1))
    controls, re = jnp.zeros(n, jnp.float32), jnp.float32(300.0)
    traj = jax.jit(make_trajectory(cfg)).lower(state, controls, re).compile()
    walls = []
    for _ in range(repeats):
        t = time.perf_counter()
        _, samples = jax.block_until_ready(traj(state, controls, re))
        walls.append(time.perf_counter() - t)
        if not bool(np.all(np.asarray(samples.finite))):
            raise FloatingPointError("the timed run diverged")
    return {"t_end": t_end, "wall_s": min(walls), "walls_s": walls, "intervals": n}


def _row(case: dict, wall: float) -> dict:
    cells = case["shape"][0] * case["shape"][1]
    batch, steps = case["batch"], case["steps"]
    return {"name": case["name"], "grid": f"{case['shape'][0]}x{case['shape'][1]}",
            "batch": batch, "ms_per_step": 1e3 * wall / steps,
            "mcell_steps_per_s": cells * batch * steps / wall / 1e6,
            "sim_time_per_wall_s": batch * case["sim_time"] / wall,
            "compile_s": case["compile_s"]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10 cells/D, fewer steps")
    ap.add_argument("--json", default=None, help="write rows and summary here")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    cfg = CylinderConfig(cells_per_d=10, re_max=250.0) if args.quick else CylinderConfig()
    intervals = 2 if args.quick else 10
    default = presets.DEFAULT_GRID
    first = CylinderConfig(cells_per_d=14, re_max=500.0, ib="mask")
    quick = presets.cfd_config("quick")
    cases = {"stock": case_stock(cfg, intervals * cfg.substeps)}
    cases.update({("uniform", b): case_ours(f"jaxfml IB, batch {b}", cfg, b, intervals)
                  for b in BATCHES})
    cases["uniform", 8, "vmap"] = case_ours("jaxfml IB, batch 8, vmap", cfg, 8, intervals,
                                            batching=jax.vmap)
    cases["uniform", 8, "chunks of 2"] = case_ours("jaxfml IB, batch 8, chunks of 2", cfg, 8,
                                               intervals, batching=chunks(2))
    cases.update({("default", b): case_ours(
        f"jaxfml IB, stretched {default.cells_per_d} cells/D{tail}", default, b, intervals)
        for b, tail in ((1, ""), (8, ", batch 8"))})
    for tail, batching in (("vmap", jax.vmap), ("loop", loop), ("chunks of 2", chunks(2))):
        cases["default", 8, tail] = case_ours(
            f"jaxfml IB, stretched {default.cells_per_d} cells/D, batch 8, {tail}", default, 8,
            intervals, batching=batching)
    cases["first"] = case_ours("jaxfml IB, first release's quick (14, mask)", first, 1,
                               intervals)
    cases["quick"] = case_ours(f"jaxfml IB, quick preset ({quick.cells_per_d} cells/D)", quick,
                               1, intervals)
    for key, c in (("default", default), ("quick", quick)):
        g = dataclasses.replace(c, ib="ghost")
        cases[key, "ghost"] = case_ours(f"jaxfml ghost cell, {key} ({g.cells_per_d} cells/D)",
                                        g, 1, intervals)
    for tail, batching in (("", None), (", loop", loop), (", chunks of 4", chunks(4))):
        cases["quick", 8, tail] = case_ours(
            f"jaxfml IB, quick preset, batch 8{tail}", quick, 8, intervals, batching=batching)
    walls = interleaved_best_times([c["fn"] for c in cases.values()], args.repeats)
    row = {k: _row(c, w) for (k, c), w in zip(cases.items(), walls, strict=True)}
    rows = list(row.values())
    per_step = lambda key: row[key]["ms_per_step"]
    t_end = 2.0 if args.quick else 200.0
    measured = time_t200(default, t_end, 1 if args.quick else 2)
    summary = {
        "ratio_vs_jaxcfd": (row["uniform", 1]["mcell_steps_per_s"]
                            / row["stock"]["mcell_steps_per_s"]),
        "t200_re300_default_seconds": measured["wall_s"] * 200.0 / t_end,
        "t200_re300_default_method": ("measured: the shorter of two T = 200 runs ("
                                      + ", ".join(f"{w:.0f}" for w in measured["walls_s"])
                                      + " s)" if t_end == 200.0 else
                                      f"--quick: a measured T = {t_end:g} run x {200 / t_end:g}"),
        "cells_default": default.cells,
        "default_grid": f"{default.shape[0]}x{default.shape[1]}, {default.cells_per_d} cells/D "
                        f"fine, stretch {default.stretch}, dt {default.dt:.4g}",
        "batch8_over_batch1": per_step(("default", 8)) / per_step(("default", 1)),
        "batch8_over_batch1_vmap": per_step(("default", 8, "vmap")) / per_step(("default", 1)),
        "batch8_over_batch1_loop": per_step(("default", 8, "loop")) / per_step(("default", 1)),
        "batch8_over_batch1_uniform": per_step(("uniform", 8)) / per_step(("uniform", 1)),
        "batch8_over_batch1_chunks2": (per_step(("default", 8, "chunks of 2"))
                                       / per_step(("default", 1))),
        "batch8_over_batch1_uniform_vmap": (per_step(("uniform", 8, "vmap"))
                                            / per_step(("uniform", 1))),
        "batch8_over_batch1_uniform_chunks2": (per_step(("uniform", 8, "chunks of 2"))
                                               / per_step(("uniform", 1))),
        "chunk_members_default": chunk_members(default.cells),
        "chunk_members_uniform": chunk_members(cfg.cells),
        "batch8_over_batch1_quick": per_step(("quick", 8, "")) / per_step("quick"),
        "batch8_over_batch1_quick_loop": per_step(("quick", 8, ", loop")) / per_step("quick"),
        "batch8_over_batch1_quick_chunks4": (per_step(("quick", 8, ", chunks of 4"))
                                             / per_step("quick")),
        "ghost_over_markers_default": per_step(("default", "ghost")) / per_step(("default", 1)),
        "ghost_over_markers_quick": per_step(("quick", "ghost")) / per_step("quick"),
        "quick_sim_time_per_wall_s": row["quick"]["sim_time_per_wall_s"],
        "quick_over_first_release_speed": (row["quick"]["sim_time_per_wall_s"]
                                           / row["first"]["sim_time_per_wall_s"]),
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "device": jax.devices()[0].device_kind, "uniform_cells_per_d": cfg.cells_per_d,
    }
    hdr = f"{'case':48s} {'grid':>9s} {'B':>2s} {'ms/step':>8s} {'Mcell-st/s':>10s} " \
          f"{'t/wall-s':>8s} {'compile':>8s}"
    print(hdr)
    for r in rows:
        print(f"{r['name']:48s} {r['grid']:>9s} {r['batch']:2d} {r['ms_per_step']:8.2f} "
              f"{r['mcell_steps_per_s']:10.1f} {r['sim_time_per_wall_s']:8.3f} "
              f"{r['compile_s']:7.1f}s")
    return finish(rows, summary, args.json)


if __name__ == "__main__":
    main()
