"""A project-made synthetic human–object workspace with known truth (tests and bench/optimize.py).

The known body (Anny, rest pose, 3 m in front of the camera) holds a known object (the
asymmetric, face-coloured L-block of :mod:`stages.object.fixture`, ``s`` metres across) in its
right hand: the block is slid out of the hand along the hand's outward direction until no hand
vertex is inside it, so hand and block touch.  The workspace gets every input ``tehor optimize``
reads, rendered with the project's own Gaussian renderer; ``object/pose.json`` holds the truth
perturbed by ``perturb_m`` metres and ``perturb_deg`` degrees (fixed directions), and
``truth.json`` the true pose.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from stages.core.camera import Camera

HOLISTIC = "A person holding a colourful wooden block in the right hand."


@dataclass
class FixtureTruth:
    """True object pose (x_world = s R x_c + t), the perturbed start, and the canonical mesh."""

    R: np.ndarray
    t: np.ndarray
    s: float
    R0: np.ndarray
    t0: np.ndarray
    mesh: object  # trimesh.Trimesh, canonical
    human_vertices: np.ndarray  # (V, 3) world
    human_faces: np.ndarray


def _rot(axis, deg) -> np.ndarray:
    a = np.asarray(axis, np.float64)
    a = a / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    th = math.radians(deg)
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K


def _human_colors(points: torch.Tensor) -> torch.Tensor:
    """A smooth procedural texture (N, 3) so that the RGB loss sees structure."""
    p = points * 6.0
    return (0.5 + 0.35 * torch.stack([torch.sin(p[:, 0] + 1.0), torch.sin(p[:, 1] * 1.3), torch.cos(p[:, 2] + p[:, 0])], 1)).clamp(0, 1)


def place_in_right_hand(body, params, mesh, s: float, R: np.ndarray) -> np.ndarray:
    """Translation that puts the canonical ``mesh`` (scaled by s, rotated by R) against the right hand."""
    from stages.core.geometry.winding import inside_mask

    out = body.forward(params)
    verts = out.vertices.detach().double().numpy()
    hand = verts[body.part_vertices("right hand").numpy()]
    c = hand.mean(0)
    pelvis = out.joints[body.joint_index("pelvis")].detach().double().numpy()
    d = (c - pelvis) * np.array([1.0, 0.0, 1.0])
    d = d / np.linalg.norm(d)
    canon = np.asarray(mesh.vertices) * s @ R.T
    faces = np.asarray(mesh.faces)

    def inside_count(offset: float) -> int:
        return int(inside_mask(verts, (canon + c + offset * d, faces)).sum())

    lo, hi = 0.0, float(np.abs(canon).max() * 2 + 0.2)
    for _ in range(30):  # smallest offset with no body vertex inside the object
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if inside_count(mid) > 0 else (lo, mid)
    return c + (hi + 0.003) * d


def make_hoi_workspace(ws: Path, size: int = 128, n_human: int = 8000, n_object: int = 3000, s: float = 0.3,
                       perturb_m: float = 0.15, perturb_deg: float = 20.0, seed: int = 0,
                       fov_deg: float = 45.0, render_backend: str = "auto") -> FixtureTruth:
    """Write a complete optimize-ready workspace into ``ws`` and return the truth."""
    from stages.core.body import load_body_model
    from stages.core.body.human_gaussians import HumanGaussians
    from stages.core.gaussians import similarity_transform
    from stages.core.imageio import write_mask, write_rgb
    from stages.core.mesh_io import save_mesh
    from stages.core.ply import write_ply
    from stages.core.render import render
    from stages.object.fixture import asymmetric_mesh, textured_background
    from stages.object.object_gaussians import mesh_to_gaussians
    from stages.object.pose import save_object_pose

    ws = Path(ws)
    for sub in ("masks", "human", "object"):
        (ws / sub).mkdir(parents=True, exist_ok=True)
    body = load_body_model("anny")
    params = body.default_params()
    params.transl = torch.tensor([0.0, 0.05, 3.0])
    hg = HumanGaussians.create(body, n=n_human, seed=seed)
    with torch.no_grad():
        hg.rgb = _human_colors(hg.canonical().means)

    mesh = asymmetric_mesh()
    R = _rot((0.3, 1.0, 0.2), 25.0)
    t = place_in_right_hand(body, params, mesh, s, R)
    obj = mesh_to_gaussians(mesh, n=n_object, seed=seed)

    cam = Camera.from_fov(size, size, fov_deg)
    bg = textured_background(size, size, seed + 7)
    with torch.no_grad():
        human = hg.posed(params)
        world_obj = similarity_transform(obj, torch.tensor(R, dtype=torch.float32), torch.tensor(t, dtype=torch.float32),
                                   torch.tensor(s, dtype=torch.float32))
        from stages.core.gaussians import Gaussians

        g = Gaussians.cat([human, world_obj])
        groups = torch.cat([torch.zeros(len(human), dtype=torch.long), torch.ones(len(world_obj), dtype=torch.long)])
        out = render(g, torch.eye(4), cam.K, size, size, background=torch.as_tensor(bg), groups=groups, n_groups=2,
                     backend=render_backend)
    write_rgb(ws / "input.png", out.rgb.numpy())
    (ws / "camera.json").write_text(json.dumps({**cam.to_dict(), "source": "synthetic"}, indent=2) + "\n")
    caption = {"object": "block", "holistic": HOLISTIC, "contact": ["right hand"], "raw": {}, "backend": "synthetic"}
    (ws / "caption.json").write_text(json.dumps(caption, indent=2) + "\n")
    write_mask(ws / "masks/human.png", (out.group_alpha[0] > 0.5).numpy())
    write_mask(ws / "masks/object.png", (out.group_alpha[1] > 0.5).numpy())
    write_rgb(ws / "background.png", bg)
    params.save(ws / "human/body.npz")
    hg.save(ws / "human/gaussians.ply", ws / "human/binding.npz")
    save_mesh(mesh, ws / "object/mesh.obj")
    write_ply(ws / "object/gaussians.ply", obj)

    dR = _rot((0.2, -0.5, 1.0), perturb_deg)
    R0 = dR @ R
    direction = np.array([1.0, -0.6, 0.4])
    t0 = t + perturb_m * direction / np.linalg.norm(direction)
    save_object_pose(ws / "object/pose.json", R0, t0, s, source="synthetic-perturbed")
    (ws / "truth.json").write_text(json.dumps({"R": R.tolist(), "t": t.tolist(), "s": s}, indent=2) + "\n")
    verts = body.forward(params).vertices.detach().double().numpy()
    return FixtureTruth(R=R, t=t, s=s, R0=R0, t0=t0, mesh=mesh, human_vertices=verts,
                        human_faces=body.faces.numpy())


def object_chamfer_m(truth: FixtureTruth, R, t, s, n: int = 4000) -> float:
    """Chamfer distance (metres, sum of the two directed mean nearest-neighbour distances) between
    the object at (R, t, s) and at the true pose, on ``n`` fixed surface samples."""
    from scipy.spatial import cKDTree

    from stages.core.mesh_io import sample_surface

    pts, _, _ = sample_surface(truth.mesh, n, seed=0)
    a = float(s) * pts @ np.asarray(R).T + np.asarray(t)
    b = truth.s * pts @ truth.R.T + truth.t
    return float(cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean())


def human_inside_fraction(truth: FixtureTruth, R, t, s, human_vertices: np.ndarray | None = None) -> float:
    """Fraction of human vertices inside the object at (R, t, s) (generalized winding number)."""
    from stages.core.geometry.winding import inside_fraction

    v = truth.human_vertices if human_vertices is None else human_vertices
    verts = float(s) * np.asarray(truth.mesh.vertices) @ np.asarray(R).T + np.asarray(t)
    return float(inside_fraction(v, (verts, np.asarray(truth.mesh.faces))))
