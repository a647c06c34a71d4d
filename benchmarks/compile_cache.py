"""What the persistent compilation cache saves a command: ``jaxfml demo`` three times in
fresh processes, with the cache off, with an empty cache, and with the cache the second
call filled (docs/design.md, section 9).

Each call is a new process, as a user's next command is, so the cache is the only thing
it can reuse. The developed state comes from the same ``--cache`` folder in every call
(one untimed call fills it first), so the calls differ only in compilation. The demo runs
its default controllers for ``--t-end`` (short by default: the saving is a fixed cost per
command, the rest of the call is the same CFD in all three) on the ``quick`` preset
(``--quick``: ``tiny``, T = 0.5, the lift law alone).

    python benchmarks/compile_cache.py [--quick] [--t-end T] [--controllers A,B] [--json PATH]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report import finish  # noqa: E402


def demo(preset: str, t_end: float, controllers: str | None, cache: str, out: str,
         env: dict) -> float:
    """Wall seconds of one ``jaxfml demo`` in a fresh process."""
    cmd = [sys.executable, "-m", "jaxfml.cli", "demo", "--preset", preset, "--t-end",
           f"{t_end:g}", "--cache", cache, "--out", out]
    cmd += ["--controllers", controllers] if controllers else []
    t = time.perf_counter()
    subprocess.run(cmd, env={**os.environ, **env}, check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL)
    return time.perf_counter() - t


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="the tiny preset")
    p.add_argument("--t-end", type=float, default=None, help="default 20 (quick: 0.5)")
    p.add_argument("--controllers", default=None,
                   help="the demo's --controllers (default: its own; quick: lift_p)")
    p.add_argument("--cache", default="runs/cache", help="developed states (kept)")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    preset = "tiny" if args.quick else "quick"
    t_end = args.t_end or (0.5 if args.quick else 20.0)
    controllers = args.controllers or ("lift_p" if args.quick else None)
    off = {"JAX_ENABLE_COMPILATION_CACHE": "false"}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        xla = {"JAX_COMPILATION_CACHE_DIR": str(Path(tmp) / "xla")}
        demo(preset, t_end, controllers, args.cache, str(Path(tmp) / "spin"), off)
        for case, env in (("cache off", off), ("empty cache", xla), ("filled cache", xla)):
            rows.append({"case": case, "seconds": demo(preset, t_end, controllers, args.cache,
                                                       str(Path(tmp) / "out"), env)})
    print(f"jaxfml demo --preset {preset} --t-end {t_end:g}"
          f"{' --controllers ' + controllers if controllers else ''}, a fresh process each:")
    print("| case | seconds |\n|---|---|")
    for r in rows:
        print(f"| {r['case']} | {r['seconds']:.1f} |")
    s = {r["case"]: r["seconds"] for r in rows}
    finish(rows, {"demo_cache_off_seconds": s["cache off"],
                  "demo_empty_cache_seconds": s["empty cache"],
                  "demo_filled_cache_seconds": s["filled cache"],
                  "saved_seconds": s["cache off"] - s["filled cache"],
                  "filled_over_off": s["filled cache"] / s["cache off"]}, args.json)


if __name__ == "__main__":
    main()
