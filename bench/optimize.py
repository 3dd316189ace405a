"""Benchmark of `tehor optimize`'s loop: wall time of N steps on the synthetic HOI workspace.

Prints a table of per-step time by phase (median over steps, and total over the run) for each
repeat, then the median over repeats.  Phases: body (body model + skinning of the human
Gaussians), render (front view, + novel view with guidance), losses (recon, contact, collision
queries), sdf (posed-human SDF rebuilds), backward (autograd through everything), optimizer
(Adam step + constraints).  Guidance ``none`` (no weights needed).

    .venv/bin/python bench/optimize.py                 # 200 steps, 256², 40k + 10k Gaussians
    .venv/bin/python bench/optimize.py --steps 20 --repeats 3 --renderer torch
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
for var, sub in {"ANNY_CACHE_DIR": "anny", "WARP_CACHE_PATH": "warp", "HF_HOME": "hf", "TEHOR_CACHE_DIR": "tehor"}.items():
    os.environ.setdefault(var, str(ROOT / ".cache" / sub))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

PHASES = ("body", "render", "losses", "sdf", "backward", "optimizer")


def run_once(ws: Path, args) -> dict:
    import torch

    from stages.base import StageContext
    from stages.optimize.loop import OptimConfig, Optimization
    from stages.optimize.stage import OptimizeParams, effective_lrs, load_inputs

    torch.set_num_threads(args.threads) if args.threads else None
    ctx = StageContext(ws=ws, out=ws / "unused", stage="optimize")
    p = OptimizeParams(paper_lrs=args.paper_lrs)
    loaded = load_inputs(ctx, p, args.resolution)
    cfg = OptimConfig(steps=args.steps, render_backend=args.renderer, seed=0, **effective_lrs(p))
    t0 = time.perf_counter()
    loop = Optimization(loaded.scene, loaded.targets, cfg)
    setup = time.perf_counter() - t0
    per_step = {k: [] for k in PHASES + ("step",)}
    prev = dict(loop.timer.total)
    t0 = time.perf_counter()
    while loop.step_index < cfg.steps:
        row = loop.step()
        now = dict(loop.timer.total)
        for k in PHASES:
            per_step[k].append(now.get(k, 0.0) - prev.get(k, 0.0))
        per_step["step"].append(row["seconds"])
        prev = now
    wall = time.perf_counter() - t0
    return {"wall": wall, "setup": setup, "per_step": per_step, "n_human": len(loaded.scene.human),
            "n_object": len(loaded.scene.object), "final": loop.history[-1]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--n-human", type=int, default=40_000)
    ap.add_argument("--n-object", type=int, default=10_000)
    ap.add_argument("--renderer", default="auto")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--paper-lrs", action="store_true")
    args = ap.parse_args()

    import torch

    from stages.optimize.fixture import make_hoi_workspace

    with tempfile.TemporaryDirectory() as tmp:
        ws = Path(tmp) / "ws"
        make_hoi_workspace(ws, size=args.resolution, n_human=args.n_human, n_object=args.n_object,
                           render_backend="torch" if args.renderer == "torch" else "auto")
        runs = [run_once(ws, args) for _ in range(args.repeats)]
    r0 = runs[0]
    print(f"\ntehor optimize loop — {args.steps} steps at {args.resolution}², guidance none, "
          f"{r0['n_human']} human + {r0['n_object']} object Gaussians, renderer {args.renderer}, "
          f"torch threads {torch.get_num_threads()}\n")
    print(f"| {'phase':<10} | {'median ms/step':>14} | {'total s':>8} | {'share':>6} |")
    print(f"|{'-' * 12}|{'-' * 16}|{'-' * 10}|{'-' * 8}|")
    walls = [r["wall"] for r in runs]
    for k in PHASES + ("step",):
        med = statistics.median(statistics.median(r["per_step"][k]) for r in runs) * 1e3
        tot = statistics.median(sum(r["per_step"][k]) for r in runs)
        share = tot / statistics.median(walls) * 100
        name = "all (step)" if k == "step" else k
        print(f"| {name:<10} | {med:>14.1f} | {tot:>8.2f} | {share:>5.1f}% |")
    print(f"\nwall time of {args.steps} steps: median {statistics.median(walls):.1f} s over {len(runs)} run(s) "
          f"({', '.join(f'{w:.1f}' for w in walls)}); setup (object SDF etc.) {r0['setup']:.2f} s; target <= 90 s")


if __name__ == "__main__":
    main()
