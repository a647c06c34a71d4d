"""Gradient of the CFD cost with respect to the controls over long horizons.

For each rematerialisation of :mod:`jaxfml.cfd.adjoint` and horizon N (intervals of 0.1),
prints the time of the jitted objective J(u) (forward), of jax.grad of it, their ratio,
and the memory XLA assigns the compiled gradient (arguments + outputs + temporaries: the
buffers live at its peak), on the ``quick`` grid at Re = 300 from the developed state
(``--quick``: the tiny grid from a perturbed start, short horizons). Compile time is
reported apart; timings are the best of ``--repeats`` runs. A second table splits one
solver step into its parts (convection + diffusion, pressure solve, the whole step) and
times each one's forward pass beside its backward pass alone (the VJP applied to a
cotangent, residuals already computed), which says where the gradient's time goes.

    python benchmarks/cfd_gradient.py [--quick] [--json PATH]
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from _report import best_time, finish

from jaxfml import presets
from jaxfml.cfd import initial_state
from jaxfml.cfd.adjoint import DEFAULT, REMAT, make_objective
from jaxfml.cfd.developed import developed_state
from jaxfml.cfd.solver import make_ops, make_pressure_solver, make_step
from jaxfml.control.cost import W_LIFT

NONE_MAX = 50
"""Longest horizon plain AD ("none") is run at (its memory grows with N)."""


def _gb(compiled) -> float:
    m = compiled.memory_analysis()
    return (m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes) / 1e9


def measure(cfg, state, re, remat: str, n: int, repeats: int) -> dict:
    """One row: forward and gradient time and memory of J over ``n`` intervals."""
    objective = make_objective(cfg, W_LIFT, remat)
    u = jnp.asarray(0.5 * np.sin(2 * np.pi * 0.21 * 0.1 * np.arange(n)), jnp.float32)
    re = jnp.float32(re)
    t = time.perf_counter()
    fwd = jax.jit(objective).lower(u, state, re).compile()
    grad = jax.jit(jax.grad(objective)).lower(u, state, re).compile()
    compile_s = time.perf_counter() - t
    fwd_s = best_time(lambda: fwd(u, state, re), repeats)
    grad_s = best_time(lambda: grad(u, state, re), repeats)
    return {"remat": remat, "intervals": n, "solver_steps": n * cfg.substeps,
            "forward_s": fwd_s, "gradient_s": grad_s, "grad_over_forward": grad_s / fwd_s,
            "gradient_gb": _gb(grad), "forward_gb": _gb(fwd), "compile_s": compile_s}


def operator_rows(cfg, state, re, repeats: int) -> list[dict]:
    """Forward and backward-only time of the parts of one solver step at ``state``."""
    ops, solve = make_ops(cfg), make_pressure_solver(cfg)
    step = make_step(cfg, diagnostics=False)
    u, v = state.u.data, state.v.data
    div = ops.divergence(u, v)
    parts = {"convection + diffusion": (lambda a, b: ops.rhs(a, b, 1.0 / re), (u, v)),
             "pressure solve": (solve, (div - jnp.mean(div),)),
             "solver step": (lambda s: step(s, jnp.float32(0.5), jnp.float32(re)), (state,))}
    apply = jax.jit(lambda f, g: f(g))
    rows = []
    for name, (fn, args) in parts.items():
        fwd = jax.jit(fn)
        out, vjp = jax.vjp(fn, *args)
        cot = jax.tree_util.tree_map(jnp.ones_like, out)
        fwd_s = best_time(lambda f=fwd, a=args: f(*a), 10 * repeats)
        bwd_s = best_time(lambda b=vjp, c=cot: apply(b, c), 10 * repeats)
        rows.append({"operator": name, "forward_ms": 1e3 * fwd_s, "vjp_ms": 1e3 * bwd_s,
                     "vjp_over_forward": bwd_s / fwd_s})
    return rows


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny grid, horizons 5 to 40")
    ap.add_argument("--json", default=None, help="write rows and summary here")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--cache", default="runs/cache")
    args = ap.parse_args(argv)
    if args.quick:
        cfg, re = presets.cfd_config("tiny"), 120.0
        state = initial_state(cfg, perturb=0.3)
        short, long_ = (5, 10), (20, 40)
    else:
        cfg, re = presets.cfd_config("quick"), 300.0
        state, _ = developed_state(cfg, re, cache_dir=args.cache)
        short, long_ = (20, 50), (100, 200)
    rows = [measure(cfg, state, re, r, n, args.repeats) for r in REMAT for n in short
            if r != "none" or n <= NONE_MAX]
    rows += [measure(cfg, state, re, DEFAULT, n, args.repeats) for n in long_]
    print(f"{'remat':>14s} {'N':>4s} {'steps':>6s} {'forward':>8s} {'gradient':>9s} "
          f"{'ratio':>6s} {'grad GB':>8s} {'fwd GB':>7s} {'compile':>8s}")
    for r in rows:
        print(f"{r['remat']:>14s} {r['intervals']:4d} {r['solver_steps']:6d} "
              f"{r['forward_s']:7.2f}s {r['gradient_s']:8.2f}s {r['grad_over_forward']:6.2f} "
              f"{r['gradient_gb']:8.3f} {r['forward_gb']:7.3f} {r['compile_s']:7.1f}s")
    parts = operator_rows(cfg, state, re, args.repeats)
    print(f"\n{'one step, part':>24s} {'forward':>9s} {'VJP alone':>10s} {'ratio':>6s}")
    for r in parts:
        print(f"{r['operator']:>24s} {r['forward_ms']:7.2f}ms {r['vjp_ms']:8.2f}ms "
              f"{r['vjp_over_forward']:6.2f}")
    pick = {(r["remat"], r["intervals"]): r for r in rows}
    mid, far = short[-1], long_[0]
    summary = {"grad_over_forward": pick[(DEFAULT, mid)]["grad_over_forward"],
               "grad_over_forward_intervals": mid,
               "peak_gb_at_100_intervals": pick[(DEFAULT, far)]["gradient_gb"],
               "peak_gb_intervals": far, "remat": DEFAULT,
               **{f"grad_over_forward_{r}_{mid}": pick[(r, mid)]["grad_over_forward"]
                  for r in REMAT if (r, mid) in pick},
               **{f"gradient_gb_{r}_{mid}": pick[(r, mid)]["gradient_gb"]
                  for r in REMAT if (r, mid) in pick},
               **{"vjp_over_forward_" + r["operator"].split()[0]: r["vjp_over_forward"]
                  for r in parts},
               "grid": f"{cfg.shape[0]}x{cfg.shape[1]}, {cfg.cells_per_d} cells/D, "
                       f"{cfg.substeps} steps per interval",
               "device": jax.devices()[0].device_kind}
    return finish(rows + parts, summary, args.json)


if __name__ == "__main__":
    main()
