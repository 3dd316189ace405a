"""Renderer speed and memory: ``torch`` vs ``cpu`` backend (issue 3).

Seeded synthetic scene: N Gaussians uniform in a 1 m cube centred 2.5 m in front of the camera,
log-scales log(0.01) + 0.2 * randn, opacity 0.8, random colours and rotations, 60 deg FoV.
For N in {10k, 60k, 200k} x {256^2, 512^2} and each backend: forward, and forward + backward of
a weighted sum of rgb/alpha/depth, median of ``--repeats`` (>= 5) runs after ``--warmup`` runs.
Each (N, res, backend) runs in its own subprocess so its peak RSS is its own.

    .venv/bin/python bench/render.py                    # full table (2 threads)
    .venv/bin/python bench/render.py --n 60000 --res 256 --backends cpu

The rows run with ``OMP_WAIT_POLICY=PASSIVE`` unless the variable is already set (``--omp-wait-policy``
overrides): on a shared, oversubscribed machine OpenMP's default spin-waiting makes every
multi-threaded torch op wait for descheduled threads (measured here at load ~14 on 2 cores: 10k
Gaussians at 256^2, 2 threads, forward+backward 1050 ms with spinning vs 60 ms passive).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("TEHOR_CACHE_DIR", str(ROOT / ".cache" / "tehor"))


def bench_scene(n: int, seed: int = 0):
    import torch

    from stages.core.gaussians import Gaussians

    gen = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 3, generator=gen) - 0.5
    means[:, 2] += 2.5
    return Gaussians(
        means=means,
        quats=torch.randn(n, 4, generator=gen),
        log_scales=math.log(0.01) + 0.2 * torch.randn(n, 3, generator=gen),
        opacity_logits=torch.full((n,), math.log(0.8 / 0.2)),
        rgb=torch.rand(n, 3, generator=gen),
    )


def run_one(n: int, res: int, backend: str, repeats: int, warmup: int, threads: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    from stages.core.camera import Camera
    from stages.core.render import render

    cam = Camera.from_fov(res, res, 60.0)
    K, V = cam.K, torch.eye(4)
    base = bench_scene(n)
    gen = torch.Generator().manual_seed(1)
    w_rgb, w_a = torch.rand(res, res, 3, generator=gen), torch.rand(res, res, generator=gen)
    bg = torch.tensor([0.5, 0.5, 0.5])

    def fwd():
        with torch.no_grad():
            return render(base, V, K, res, res, background=bg, backend=backend)

    g = base.map(lambda t: t.clone().requires_grad_(True))

    def fwd_bwd():
        out = render(g, V, K, res, res, background=bg, backend=backend)
        ((out.rgb * w_rgb).sum() + (out.alpha * w_a).sum() + 0.1 * (out.depth * w_a).sum()).backward()
        return out

    def timed(fn) -> list[float]:
        for _ in range(warmup):
            fn()
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return ts

    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t_f = timed(fwd)
    t_fb = timed(fwd_bwd)
    out = fwd()
    return {
        "n": n, "res": res, "backend": out.backend,
        "fwd_ms": 1000 * statistics.median(t_f), "fwd_bwd_ms": 1000 * statistics.median(t_fb),
        "fwd_bwd_min_ms": 1000 * min(t_fb), "fwd_min_ms": 1000 * min(t_f),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "rss_setup_mb": rss_before, "visible": out.n_visible, "coverage": float(out.alpha.mean()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, nargs="+", default=[10_000, 60_000, 200_000])
    ap.add_argument("--res", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--backends", nargs="+", default=["torch", "cpu"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None, help="also write the rows to this file")
    ap.add_argument("--omp-wait-policy", default=os.environ.get("OMP_WAIT_POLICY", "PASSIVE"),
                    help="OMP_WAIT_POLICY for the benchmark processes (default PASSIVE)")
    ap.add_argument("--one", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.repeats < 5:
        ap.error("--repeats must be >= 5 (the table reports medians)")
    if a.one:
        print(json.dumps(run_one(a.n[0], a.res[0], a.backends[0], a.repeats, a.warmup, a.threads)))
        return

    # build the extension once up front so no row pays the compile time
    from stages.core.render.raster_cpu import cpu_extension_available

    if "cpu" in a.backends and not cpu_extension_available():
        print("warning: the cpu backend could not be built; its rows will show the torch fallback", file=sys.stderr)
    rows = []
    for n in a.n:
        for res in a.res:
            for be in a.backends:
                cmd = [sys.executable, __file__, "--one", "--n", str(n), "--res", str(res), "--backends", be,
                       "--repeats", str(a.repeats), "--warmup", str(a.warmup), "--threads", str(a.threads)]
                env = dict(os.environ, OMP_WAIT_POLICY=a.omp_wait_policy)
                p = subprocess.run(cmd, capture_output=True, text=True, env=env)
                if p.returncode != 0:
                    print(f"N={n} res={res} {be}: failed: {p.stderr.strip().splitlines()[-1:]}", file=sys.stderr)
                    continue
                rows.append(json.loads(p.stdout.strip().splitlines()[-1]))
                print(f"  done N={n} {res}^2 {be}", file=sys.stderr, flush=True)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2) + "\n")
    _print_table(rows, a)
    if os.getloadavg()[0] > (os.cpu_count() or 1):
        print("note: the machine was busy (load average above the CPU count); timings are inflated")


def _print_table(rows: list[dict], a) -> None:
    by = {(r["n"], r["res"], r["backend"]): r for r in rows}
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\nrender bench: median of {a.repeats} runs after {a.warmup} warm-up (and the fastest, 'min'), "
          f"{a.threads} threads, OMP_WAIT_POLICY={a.omp_wait_policy}, torch {__import__('torch').__version__}, "
          f"{os.cpu_count()} CPUs, load {load:.1f} at the end")
    hdr = f"{'N':>7} {'res':>5} | {'torch fwd':>10} {'torch f+b':>10} {'torch RSS':>10} | " \
          f"{'cpu fwd':>8} {'cpu f+b':>8} {'(min)':>8} {'cpu RSS':>8} | {'f+b ratio':>9} | {'cover':>5}"
    print(hdr)
    print("-" * len(hdr))
    for n in a.n:
        for res in a.res:
            t, c = by.get((n, res, "torch")), by.get((n, res, "cpu"))

            def f(r, k, unit=""):
                return f"{r[k]:.0f}{unit}" if r else "-"

            ratio = f"{t['fwd_bwd_ms'] / c['fwd_bwd_ms']:.1f}x" if t and c else "-"
            cover = (c or t or {}).get("coverage")
            print(f"{n:>7} {res:>4}² | {f(t, 'fwd_ms', ' ms'):>10} {f(t, 'fwd_bwd_ms', ' ms'):>10} "
                  f"{f(t, 'peak_rss_mb', ' MB'):>10} | {f(c, 'fwd_ms', ' ms'):>8} {f(c, 'fwd_bwd_ms', ' ms'):>8} "
                  f"{f(c, 'fwd_bwd_min_ms', ' ms'):>8} "
                  f"{f(c, 'peak_rss_mb', ' MB'):>8} | {ratio:>9} | {cover if cover is None else round(cover, 2)!s:>5}")


if __name__ == "__main__":
    main()
