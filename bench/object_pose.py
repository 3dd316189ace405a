"""Weight-free object pose init on the synthetic fixture: accuracy and time per configuration.

    .venv/bin/python bench/object_pose.py [--seeds 20] [--quick]

For each (bbox jitter, rotation candidates, colour term) configuration: GrabCut mask from the
jittered true box, rotation search + hill-climb, renderer IoU refinement; prints the share of
cases under 30 deg, median rotation error, median posed-silhouette IoU vs the true mask, median
GrabCut IoU and median seconds per case.  The fixture mesh is asymmetric (no symmetry correction).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
for var, sub in {"TEHOR_CACHE_DIR": "tehor", "HF_HOME": "hf", "MPLCONFIGDIR": "mpl"}.items():
    os.environ.setdefault(var, str(ROOT / ".cache" / sub))

import numpy as np  # noqa: E402

from stages.core.mesh_io import vertex_colors  # noqa: E402
from stages.object.fixture import jittered_box, make_object_scene  # noqa: E402
from stages.object.masks import grabcut_mask  # noqa: E402
from stages.object.object_gaussians import mesh_to_gaussians  # noqa: E402
from stages.object.pose import rotation_error_deg  # noqa: E402
from stages.object.pose_init import search_pose  # noqa: E402
from stages.object.pose_refine import refine_pose_iou  # noqa: E402
from stages.object.raster import mask_iou, silhouette  # noqa: E402


def run_case(seed: int, jitter: float, n_rot: int, use_color: bool, refine_steps: int = 10):
    sc = make_object_scene(seed)
    t0 = time.perf_counter()
    mask = grabcut_mask(sc.image, jittered_box(sc.mask, jitter, seed + 100), seed=seed) if jitter >= 0 else sc.mask
    v, f = np.asarray(sc.mesh.vertices), np.asarray(sc.mesh.faces)
    est = search_pose(v, f, mask, sc.K, size_m=sc.s, image=sc.image if use_color else None,
                      colors=vertex_colors(sc.mesh) if use_color else None, n_rotations=n_rot)
    R, t, s = est.R, est.t, est.s
    if refine_steps:
        g = mesh_to_gaussians(sc.mesh, n=3000, seed=seed)
        R, t, s, _ = refine_pose_iou(g, R, t, s, mask, sc.K, steps=refine_steps, mesh=(v, f))
    dt = time.perf_counter() - t0
    sil = silhouette(s * v @ R.T + t, f, sc.K, sc.mask.shape[1], sc.mask.shape[0])
    return rotation_error_deg(R, sc.R), mask_iou(sil, sc.mask), mask_iou(mask, sc.mask), dt


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--quick", action="store_true", help="only the issue's configuration")
    a = ap.parse_args()
    configs = [(0.10, 512, True)]
    if not a.quick:
        configs += [(0.0, 512, True), (0.20, 512, True), (0.10, 128, True), (0.10, 64, True), (0.10, 512, False)]
    print(f"object pose init, synthetic fixture, {a.seeds} seeds per row (CPU)")
    print(f"{'jitter':>6} {'rots':>5} {'colour':>6} | {'<30deg':>6} {'med err':>8} {'pose IoU':>8} {'GrabCut IoU':>11} {'s/case':>7}")
    for jitter, n_rot, color in configs:
        rows = np.array([run_case(s, jitter, n_rot, color) for s in range(a.seeds)])
        print(f"{jitter:>6.2f} {n_rot:>5d} {str(color):>6} | {np.mean(rows[:, 0] < 30):>6.2f} {np.median(rows[:, 0]):>7.1f}° "
              f"{np.median(rows[:, 1]):>8.3f} {np.median(rows[:, 2]):>11.3f} {np.median(rows[:, 3]):>7.2f}")


if __name__ == "__main__":
    main()
