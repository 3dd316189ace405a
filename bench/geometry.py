"""Geometry speed (issue 10): fast paths vs their references, median of several runs.

Seeded scenes: a bumpy icosphere "object" (subdiv 4: 5k faces, or 6: 82k faces) and random
query points around it; a point cloud pair of 40k x 10k (the optimizer's contact loss size).

    .venv/bin/python bench/geometry.py               # the table
    .venv/bin/python bench/geometry.py --repeats 3 --quick

Rows: nearest_distance to a point cloud (kdtree vs brute cdist), to a mesh (kdtree vs brute
all-pairs), with backward; winding number (AABB prefilter vs none); the collision SDF's sample winding
number (matmul vs direct sum); Chamfer 10k; the contact
shift on a 10k-vertex plate.  With --device cuda the brute paths also run on the GPU.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def blob(subdiv: int, seed: int = 0):
    import numpy as np
    import trimesh

    rng = np.random.default_rng(seed)
    m = trimesh.creation.icosphere(subdivisions=subdiv)
    r = 1.0 + 0.2 * rng.random(len(m.vertices))
    return trimesh.Trimesh(m.vertices * r[:, None] * 0.3, m.faces, process=False)


def timeit(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def main() -> None:
    import numpy as np
    import torch

    from stages.core.geometry import (
        chamfer_cm,
        closest_on_mesh,
        nearest_distance,
        winding_number,
        winding_number_numpy,
    )
    from stages.core.geometry.sdf import (
        SurfaceSamples,
        sample_winding_number,
        sample_winding_number_reference,
    )
    from stages.mesh.contact_shift import contact_consistent_shift

    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="skip the slow reference rows on big inputs")
    ap.add_argument("--device", default="cpu")
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    rows = []

    def row(name, size, fn, reps=a.repeats):
        rows.append((name, size, timeit(fn, reps)))
        print(f"  {name:<44} {size:<18} {rows[-1][2] * 1000:10.1f} ms", flush=True)

    pts = torch.tensor(rng.normal(size=(40000, 3)) * 0.3, dtype=torch.float32, device=a.device, requires_grad=True)
    cloud = torch.tensor(rng.normal(size=(10000, 3)) * 0.3, dtype=torch.float32, device=a.device)
    print(f"device {a.device}, torch threads {torch.get_num_threads()}, median of {a.repeats}")
    for method in ("kdtree", "brute"):
        row(f"nearest_distance cloud fwd+bwd ({method})", "40k x 10k",
            lambda m=method: nearest_distance(pts, cloud, method=m).sum().backward())
    row("reference: cdist().min() fwd+bwd", "40k x 10k (chunk 4k)", lambda: sum(
        torch.cdist(pts[s:s + 4000], cloud).min(1).values.sum() for s in range(0, 40000, 4000)).backward(), 1)
    small, big = blob(4), blob(6)
    q = torch.tensor(rng.normal(size=(10000, 3)) * 0.35, dtype=torch.float64, device=a.device, requires_grad=True)
    for mesh, label in ((small, "10k pts x 5k faces"), (big, "10k pts x 82k faces")):
        row("nearest_distance mesh fwd+bwd (kdtree)", label, lambda m=mesh: nearest_distance(q, m, method="kdtree").sum().backward())
        if not (a.quick and mesh is big):
            row("nearest_distance mesh fwd+bwd (brute ref)", label,
                lambda m=mesh: nearest_distance(q, m, method="brute").sum().backward(), 1 if mesh is big else a.repeats)
    wq = rng.uniform(-1.0, 1.0, size=(10000, 3))
    row("winding_number (AABB prefilter)", "10k pts x 5k faces", lambda: winding_number(wq, small))
    row("winding_number (no prefilter, ref)", "10k pts x 5k faces", lambda: winding_number(wq, small, prefilter=False), 1)
    row("winding_number_numpy (prefilter; inside_mask)", "10k pts x 5k faces",
        lambda: winding_number_numpy(wq, small, prefilter=True))
    bv, bf = torch.tensor(big.vertices, dtype=torch.float32), torch.tensor(big.faces)
    smp = SurfaceSamples.draw(bv, bf, 40000, torch.Generator().manual_seed(0))
    sp, sn = smp.points_normals(bv, bf)
    sq = torch.tensor(rng.uniform(-0.4, 0.4, size=(2000, 3)), dtype=torch.float32)
    area = smp.area_each(bv, bf)
    dq, dp, dn = sq.to(a.device), sp.to(a.device), sn.to(a.device)  # copied once, outside the timed call
    row("sample_winding_number (matmul; collision SDF)", "2k pts x 40k samples",
        lambda: sample_winding_number(dq, dp, dn, area))
    row("sample_winding_number_reference (direct, f64)", "2k pts x 40k samples",
        lambda: sample_winding_number_reference(sq, sp, sn, area), 1)
    row("closest_on_mesh max_distance=5cm (contact)", "10k pts x 82k faces",
        lambda: closest_on_mesh(q.detach().numpy(), big, max_distance=0.05))
    other = blob(4, seed=1)
    row("chamfer_cm (points mode)", "10k + 10k samples", lambda: chamfer_cm(small, other))
    row("chamfer_cm (surface mode)", "10k + 10k samples", lambda: chamfer_cm(small, other, mode="surface"), 3)
    import trimesh

    plate = trimesh.creation.box(extents=(0.6, 0.6, 0.01)).subdivide_to_size(0.01)
    plate.apply_translation((0, 0, 0.37))
    sphere = blob(5)
    row("contact_consistent_shift", f"{len(plate.vertices)} obj v, {len(sphere.vertices)} human v",
        lambda: contact_consistent_shift(sphere.vertices, sphere.faces, plate.vertices, plate.faces,
                                         sphere.vertices, plate.vertices), 3)
    print("\n| operation | size | median |\n|---|---|---|")
    for name, size, t in rows:
        print(f"| {name} | {size} | {t * 1000:.1f} ms |")


if __name__ == "__main__":
    main()
