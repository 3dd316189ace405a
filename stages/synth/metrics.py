"""Score a reconstruction (human mesh + object mesh) against a synthetic scene's GT, and compose
the *initial* state of a workspace (init-human's body + init-object's pose) into meshes.

The same function scores the state before optimization and after it, so the demo's and the
benchmark's before/after columns are comparable.  Metrics follow the paper (section 4.2) with
the root alignment: the prediction (human and object together) is translated so that its root
joint (pelvis) coincides with the GT's.
  - CD_human, CD_object: Chamfer distance in cm (``stages.core.geometry.chamfer_cm``: sum of the
    two directed mean nearest-neighbour distances over 10k surface samples).
  - contact: F1 of the predicted contact map (human vertices within 5 cm of the predicted object)
    vs the GT one (``gt/human_contact.npy``); None for GT without contact.
  - collision: % of predicted human vertices inside the predicted object (winding number).

:func:`best_object_depth` is a diagnostic, not a metric of the paper: the lowest CD_object over the
object's image-preserving depths (the object scaled about the camera centre), the human as predicted.
It bounds what any placement of the object consistent with the image can reach against that body, so
it separates the body's share of the object error from the object placement's.
:func:`body_distance_ratio` is another: the predicted root's distance from the camera over the GT's.  One
image cannot tell a body from one k times as large and k times as far; the fit takes Anny's average adult
size, so a taller or shorter person comes out at k ≠ 1, and the root alignment carries that into every
relative offset of the object (docs/departures.md, session 13).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh

CONTACT_THRESH = 0.05
DEPTH_SPAN = 0.2  # best_object_depth searches k in [e^-span, e^span] (±20 % along the rays)


def _mesh(path: Path) -> trimesh.Trimesh:
    from stages.core.geometry import load_mesh

    return load_mesh(path)


def score(human: trimesh.Trimesh, obj: trimesh.Trimesh, gt_dir: Path, body=None,
          pred_root: np.ndarray | None = None) -> dict:
    """Metrics of (human, object) world meshes vs ``gt_dir`` (a scene's ``gt/`` folder).

    ``pred_root`` (3,) the predicted root joint (default: mean of the human vertices, and likewise for the GT).
    """
    from stages.core.geometry import chamfer_cm, contact_f1, contact_vertices, inside_fraction

    gt_dir = Path(gt_dir)
    gt_h, gt_o = _mesh(gt_dir / "human_mesh.obj"), _mesh(gt_dir / "object_mesh.obj")
    shift = _root_shift(gt_dir, body, pred_root, human, gt_h)
    h = trimesh.Trimesh(np.asarray(human.vertices) + shift, human.faces, process=False)
    o = trimesh.Trimesh(np.asarray(obj.vertices) + shift, obj.faces, process=False)
    gt_contact = np.load(gt_dir / "human_contact.npy")
    out = {
        "cd_human_cm": chamfer_cm(h, gt_h),
        "cd_object_cm": chamfer_cm(o, gt_o),
        "collision_pct": 100.0 * inside_fraction(np.asarray(h.vertices), o),
        "alignment": "root (translate the prediction so its pelvis matches the GT's)",
    }
    if len(h.vertices) == len(gt_contact) and gt_contact.any():
        pred_contact = contact_vertices(np.asarray(h.vertices), o, CONTACT_THRESH)
        out["contact_f1"] = contact_f1(pred_contact, gt_contact)["f1"]
    else:
        out["contact_f1"] = None
    return out


def _root_shift(gt_dir: Path, body, pred_root: np.ndarray | None, human: trimesh.Trimesh,
                gt_human: trimesh.Trimesh | None = None) -> np.ndarray:
    """(3,) translation putting the predicted root on the GT's (see :func:`score`); the meshes' centroids
    stand in for a missing ``pred_root`` (``gt_human`` is read from ``gt_dir`` only then, when not given)."""
    gt_root = body_root(Path(gt_dir) / "body.npz", body)
    if pred_root is None:
        gt_human = gt_human if gt_human is not None else _mesh(gt_dir / "human_mesh.obj")
        pred_root = np.asarray(human.vertices).mean(0) - np.asarray(gt_human.vertices).mean(0) + gt_root
    return gt_root - np.asarray(pred_root, dtype=np.float64)


def body_distance_ratio(pred_root: np.ndarray, gt_dir: Path, body=None) -> float:
    """|pred_root| / |GT root|: the predicted pelvis's distance from the camera (at the origin of the
    camera-frame meshes) over the GT pelvis's; 1 for a body at the right scale and depth."""
    gt_root = body_root(Path(gt_dir) / "body.npz", body)
    return float(np.linalg.norm(np.asarray(pred_root, dtype=np.float64)) / np.linalg.norm(gt_root))


def best_object_depth(human: trimesh.Trimesh, obj: trimesh.Trimesh, gt_dir: Path, body=None,
                      pred_root: np.ndarray | None = None, span: float = DEPTH_SPAN) -> dict:
    """``{"cd_object_cm", "k"}``: the lowest root-aligned CD_object over the object scaled about the camera
    centre by k in [e^-span, e^span] (its image unchanged), human and root as predicted.

    Camera-frame meshes (the camera at the origin).  A grid of 2 % steps, then 0.25 % steps around the best;
    k = 1 is on the grid, so the result is never above :func:`score`'s CD_object.
    """
    from stages.core.geometry import chamfer_cm
    from stages.core.geometry.sampling import sample_surface

    gt_dir = Path(gt_dir)
    shift = _root_shift(gt_dir, body, pred_root, human)
    # area-uniform samples scale with the mesh (same seed, same triangles and barycentres): sampling once
    # and scaling the points gives chamfer_cm of the scaled mesh
    pred = sample_surface(obj, n=10000, seed=0)[0]
    gt = sample_surface(_mesh(gt_dir / "object_mesh.obj"), n=10000, seed=0)[0]

    def cd(log_k: float) -> float:
        return chamfer_cm(np.exp(log_k) * pred + shift, gt)

    n = max(1, int(round(span / 0.02)))
    tried = {float(x): cd(float(x)) for x in 0.02 * np.arange(-n, n + 1)}  # log k = 0 exactly among them
    best = min(tried, key=tried.get)
    tried |= {float(x): cd(float(x)) for x in best + 0.0025 * np.arange(-7, 8) if float(x) not in tried}
    best = min(tried, key=tried.get)
    return {"cd_object_cm": tried[best], "k": float(np.exp(best))}


def object_mesh_from_pose(canonical: trimesh.Trimesh, pose_path: Path) -> trimesh.Trimesh:
    """The canonical object mesh placed by a pose.json (``x_world = s * R @ x_canon + t``)."""
    from stages.object.pose import load_object_pose

    R, t, s = load_object_pose(pose_path)
    v = s * np.asarray(canonical.vertices) @ np.asarray(R).T + np.asarray(t)
    return trimesh.Trimesh(v, canonical.faces, process=False)


def body_root(body_npz: Path, body=None) -> np.ndarray:
    """The root joint (pelvis, (3,) float64) of a body.npz; the joints only, no mesh."""
    import torch

    from stages.core.body import BodyParams, load_body_model

    body = body or load_body_model("anny")
    with torch.no_grad():
        out = body.forward(BodyParams.load(body_npz), vertices=False)
    return out.joints[body.joint_index("pelvis")].double().numpy()


def body_mesh(body_npz: Path, body=None) -> tuple[trimesh.Trimesh, np.ndarray]:
    """(posed body mesh, root joint (3,)) of a body.npz."""
    import torch

    from stages.core.body import BodyParams, load_body_model

    body = body or load_body_model("anny")
    with torch.no_grad():
        out = body.forward(BodyParams.load(body_npz))
    root = out.joints[body.joint_index("pelvis")].double().numpy()
    return trimesh.Trimesh(out.vertices.double().numpy(), body.faces.numpy(), process=False), root


def _canonical_object(ws: Path, fallback: Path | None) -> trimesh.Trimesh:
    for rel in ("object/mesh.obj", "object/mesh.glb", "object/mesh.ply"):
        if (ws / rel).is_file():
            return _mesh(ws / rel)
    if fallback is not None:
        return _mesh(fallback)
    raise FileNotFoundError(f"{ws}: no object/mesh.* to place (run init-object with --mesh or a primitive)")


def initial_state(ws: Path, template: Path | None = None) -> tuple[trimesh.Trimesh, trimesh.Trimesh, np.ndarray]:
    """(human, object, root (3,)) of the state the init stages produced: human/body.npz + object/pose.json."""
    ws = Path(ws)
    human, root = body_mesh(ws / "human" / "body.npz")
    return human, object_mesh_from_pose(_canonical_object(ws, template), ws / "object" / "pose.json"), root


def final_state(ws: Path) -> tuple[trimesh.Trimesh, trimesh.Trimesh, np.ndarray]:
    """(human, object, root (3,)): to-mesh's meshes, the root from optimize/body.npz."""
    ws = Path(ws)
    _, root = body_mesh(ws / "optimize" / "body.npz")
    return _mesh(ws / "mesh" / "human_mesh.obj"), _mesh(ws / "mesh" / "object_mesh.obj"), root


def score_initial_state(ws: Path, gt_dir: Path, template: Path | None = None) -> dict:
    """Metrics of :func:`initial_state`."""
    human, obj, root = initial_state(ws, template)
    return score(human, obj, gt_dir, pred_root=root)


def score_final_state(ws: Path, gt_dir: Path) -> dict:
    """Metrics of :func:`final_state`."""
    human, obj, root = final_state(ws)
    return score(human, obj, gt_dir, pred_root=root)


def write_metrics(path: Path, data: dict) -> None:
    Path(path).write_text(json.dumps(data, indent=2) + "\n")
