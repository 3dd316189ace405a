"""init-human wall time on CPU (Anny warm): the whole stage for 40k anchors, and its pieces.

    .venv/bin/python bench/init_human.py [--runs 3] [--n 40000] [--size 512]

Prints median seconds over the runs (the Anny build is done once before timing, as in a warm
process).  Target (issue 4): <= 60 s for 40k anchors on CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
for var, sub in {"ANNY_CACHE_DIR": "anny", "WARP_CACHE_PATH": "warp", "TEHOR_CACHE_DIR": "tehor"}.items():
    os.environ.setdefault(var, str(ROOT / ".cache" / sub))
# OpenMP threads that spin while waiting collapse on an oversubscribed machine (10-50x slower small ops);
# must be set before torch loads.  Override with OMP_WAIT_POLICY=ACTIVE to compare.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def median_ms(fn, n=7):
    fn()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1000 * statistics.median(ts)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--n", type=int, default=40_000)
    ap.add_argument("--size", type=int, default=512, help="image height (width = 3/4)")
    args = ap.parse_args()

    import torch
    from fixtures_human import known_pose, synthetic_person

    from stages.core.body import HumanGaussians, load_body_model
    from stages.core.body.skinning import blend_quats, blend_quats_reference, bone_quats, lbs, lbs_reference
    from stages.core.imageio import write_mask, write_rgb
    from stages.human.stage import STAGE, HumanParams
    from tehor_cli.runner import run_stage

    t = time.perf_counter()
    body = load_body_model("anny")
    print(f"Anny build (cache warm): {time.perf_counter() - t:.1f} s;  torch threads: {torch.get_num_threads()}, "
          f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY')}, load average {os.getloadavg()[0]:.1f}")

    # ---- pieces -------------------------------------------------------------------------
    p = known_pose(body)
    hg = HumanGaussians.create(body, n=args.n)
    out = body.forward(p)
    T = out.bone_transforms.detach()
    x = hg.surface_points(out.rest_vertices.detach())

    def fwd_bwd_body():
        q = p.clone().requires_grad_(True)
        body.keypoints_coco17(body.forward(q)).sum().backward()

    def posed_fast(grad=False):
        Tg = T.clone().requires_grad_(grad)
        with torch.set_grad_enabled(grad):
            y = lbs(x, hg.dense_weights, Tg).sum() + blend_quats(hg.dense_weights, bone_quats(Tg), hg._dominant).sum()
        if grad:
            y.backward()

    def posed_ref(grad=False):
        Tg = T.clone().requires_grad_(grad)
        with torch.set_grad_enabled(grad):
            y = (lbs_reference(x, hg.skin_weights, hg.skin_indices, Tg).sum()
                 + blend_quats_reference(hg.skin_weights, hg.skin_indices, bone_quats(Tg)).sum())
        if grad:
            y.backward()

    rows = [
        ("body forward (no grad)", median_ms(lambda: body.forward(p.detach()))),
        ("body forward + backward", median_ms(fwd_bwd_body)),
        (f"Gaussian skinning {args.n} fast (dense matmul), forward", median_ms(posed_fast)),
        (f"Gaussian skinning {args.n} reference (per slot), forward", median_ms(posed_ref)),
        (f"Gaussian skinning {args.n} fast, forward + backward", median_ms(lambda: posed_fast(True))),
        (f"Gaussian skinning {args.n} reference, forward + backward", median_ms(lambda: posed_ref(True))),
        (f"HumanGaussians.create({args.n})", median_ms(lambda: HumanGaussians.create(body, n=args.n), n=3)),
    ]
    print("\n| piece | median ms |\n|---|---|")
    for name, ms in rows:
        print(f"| {name} | {ms:.1f} |")

    # ---- whole stage -----------------------------------------------------------------------
    H = args.size
    W = H * 3 // 4
    s = synthetic_person(body, width=W, height=H, n=20000)
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        kp = tmp / "kp.json"
        kp.write_text(json.dumps({"keypoints": s["keypoints"].reshape(-1).tolist()}))
        mask = write_mask(tmp / "mask.png", s["mask"])
        for r in range(args.runs):
            ws = tmp / f"ws{r}"
            ws.mkdir()
            write_rgb(ws / "input.png", s["image"])
            (ws / "camera.json").write_text(json.dumps({**s["camera"].to_dict(), "source": "bench"}))
            t = time.perf_counter()
            run_stage(STAGE, ws, HumanParams(keypoints=kp, mask=mask, n_gaussians=args.n))
            wall = time.perf_counter() - t
            info = json.loads((ws / "manifest.json").read_text())
            rec = json.dumps(info)
            results.append((wall, rec))
    walls = [w for w, _ in results]
    print(f"\n| init-human, {W}x{H}, {args.n} anchors, keypoints + mask files | seconds |\n|---|---|")
    print(f"| wall time, median of {args.runs} | {statistics.median(walls):.1f} |")
    print(f"| min / max | {min(walls):.1f} / {max(walls):.1f} |")
    try:
        load = os.getloadavg()[0]
        print(f"| load average (1 min) at the end | {load:.1f} |")
    except OSError:
        pass


if __name__ == "__main__":
    main()
