"""Generate one seeded synthetic HOI scene and write its image, the pipeline's inputs and the GT.

``generate_scene(scenario, seed, size)`` poses an Anny body (recipe aims + a random phenotype),
builds and textures the object, places it (``placement``), frames a camera, renders human and
object as surface Gaussians over a procedural background with ``stages.core.render.render`` and
derives masks (per-group alpha), keypoints (COCO-17 + COCO-WholeBody feet and hands: GT projection + pixel
noise + dropout) and GT
contact labels.  ``write_scene(scene, folder)`` writes::

    input.png  camera.json  caption.json (typed caption: object, description, contact)
    masks/human.png  masks/object.png  keypoints.json  object_template.obj (canonical true mesh)
    gt/human_mesh.obj  gt/object_mesh.obj  gt/body.npz  gt/object_pose.json
    gt/human_contact.npy  gt/scene.json  gt/meta.json  gt/background.png

World = camera frame (OpenCV), metres.  ``gt/object_pose.json`` follows docs/CONTRACTS.md:
``x_world = s * R @ x_canon + t`` with ``object_template.obj`` the canonical mesh.
"""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import trimesh

from stages.core.body.model import BODY_ROWS
from stages.core.body.vocabulary import PARTS
from stages.core.camera import Camera
from stages.core.gaussians import Gaussians
from stages.synth.background import procedural_background
from stages.synth.meshes import ObjectSpec, build, canonicalize
from stages.synth.placement import place_object
from stages.synth.posing import matrix_to_rotvec, rotvec_to_matrix, solve_pose
from stages.synth.recipes import Scenario, get_scenario
from stages.synth.surface import surface_gaussians
from stages.synth.textures import SKIN_TONES, Texture, random_texture

FOV_DEG = 50.0
# bumped when the files a scene writes change for the same (scenario, seed, size); gt/scene.json records it
# and `tehor demo` regenerates a scene written by another version (2: keypoints.json has the 65 WHOLEBODY rows;
# 3: the people are adults by Anny's age calibration; 4: crisp edges, the masks on the mesh silhouettes)
GENERATOR_VERSION = 4
# Surface splats: HUMAN_SPLATS_512 on the body at 512 px (scaled with the image area), the object at the same
# density, each with a tangential sigma of SPLAT_SCALE x the sample spacing.  A splat at a face's edge reaches
# about 1.16 sigma past it at alpha 0.5, so this keeps the rendered edges, and the masks thresholded from them,
# within about 0.1 px of the mesh silhouette.  Until version 3: 36 000 splats at 0.9 x spacing, whose edges
# (and masks) lay about 1 px outside the mesh -- 8-23 % of a box's mask at 256 px (docs/departures.md).
HUMAN_SPLATS_512 = 240_000
SPLAT_SCALE = 0.5
CONTACT_THRESH = 0.05  # m, the paper's contact definition (section 4.2)


@dataclass
class KeypointNoise:
    """Pixel noise (std, in pixels of a 512-pixel image, scaled with the size) and dropout probability;
    ``hands_and_feet`` False leaves the COCO-WholeBody foot and hand rows at confidence 0 (a COCO-17 detector)."""

    sigma_px: float = 3.0
    dropout: float = 0.1
    hands_and_feet: bool = True


@dataclass
class Scene:
    """A generated scene.  Images float32 (H, W, 3); masks bool (H, W); meshes in world space."""

    scenario: str
    seed: int
    image: np.ndarray
    background: np.ndarray
    camera: Camera
    human_mask: np.ndarray
    object_mask: np.ndarray
    human_mesh: trimesh.Trimesh
    object_mesh: trimesh.Trimesh
    object_canonical: trimesh.Trimesh
    object_pose: dict
    body_params: object  # stages.core.body.BodyParams (world)
    keypoints: np.ndarray  # (65, 3) x, y, confidence (rows: stages.core.body.WHOLEBODY)
    keypoints_gt: np.ndarray  # (65, 2) noiseless projection
    contact: np.ndarray  # (V,) bool
    caption: dict
    info: dict = field(default_factory=dict)


def _human_texture(body, rest_vertices: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-vertex colours (V, 3): skin, hair, a patterned shirt, trousers and shoes by body part."""
    names = [PARTS[int(i)] for i in body.vertex_parts]
    skin = np.array(SKIN_TONES[int(rng.integers(0, len(SKIN_TONES)))])
    shirt = random_texture(rng)
    pants = random_texture(rng, patterns=("solid", "noise", "stripes"))
    pants = Texture(pants.pattern, tuple(np.array(pants.color_a) * 0.6), tuple(np.array(pants.color_b) * 0.6),
                    pants.period, 1, pants.seed)
    shoes = np.array([0.12, 0.12, 0.14]) + rng.uniform(0, 0.2)
    hair = np.array([0.15, 0.1, 0.06]) * rng.uniform(0.5, 2.5)
    long_sleeves = bool(rng.random() < 0.5)
    colors = np.tile(skin, (len(names), 1)).astype(np.float64)
    shirt_parts = {"chest", "back", "left shoulder", "right shoulder", "left upper arm", "right upper arm"}
    if long_sleeves:
        shirt_parts |= {"left forearm", "right forearm"}
    pants_parts = {"hips", "left thigh", "right thigh", "left knee", "right knee", "left lower leg", "right lower leg"}
    is_shirt = np.array([n in shirt_parts for n in names])
    is_pants = np.array([n in pants_parts for n in names])
    is_foot = np.array([n.endswith("foot") for n in names])
    is_head = np.array([n == "head" for n in names])
    colors[is_shirt] = shirt(rest_vertices[is_shirt])
    colors[is_pants] = pants(rest_vertices[is_pants])
    colors[is_foot] = shoes
    if is_head.any():  # hair: the top and back of the head (body frame: y down, back +z)
        hv = rest_vertices[is_head]
        top = hv[:, 1].min()
        h = (hv[:, 1] < top + 0.09) | ((hv[:, 2] > hv[:, 2].mean() + 0.03) & (hv[:, 1] < top + 0.16))
        idx = np.nonzero(is_head)[0][h]
        colors[idx] = hair
    return np.clip(colors, 0, 1)


def _phenotype(rng: np.random.Generator) -> np.ndarray:
    """Anny shape (gender, age, muscle, weight, height, proportions): adults of varied build.

    Ages 0.77-0.83 are 18-64 years in Anny's calibration; heights 0.22-0.52 are centred on its calibrated
    adult mean (``ADULT_SHAPE``), about 1.5-1.9 m over the genders.  Until generator version 3 the ages
    were 0.45-0.65 (11-16 years) and heights 0.3-0.8 (docs/departures.md, session 11).
    """
    return np.array([rng.uniform(0, 1), rng.uniform(0.77, 0.83), rng.uniform(0.3, 0.7), rng.uniform(0.3, 0.7),
                     rng.uniform(0.22, 0.52), rng.uniform(0.35, 0.65)], dtype=np.float32)


def pose_body(body, scenario: Scenario, shape: np.ndarray):
    """BodyParams (zero global orientation and translation) of ``scenario``'s pose for ``shape``."""
    params = body.default_params()
    params.shape = torch.as_tensor(shape, dtype=torch.float32)
    with torch.no_grad():
        rest = body.forward(params)
    heads = rest.joints[: body.n_bones].double().numpy()
    deltas = solve_pose(body.bone_names, np.array(body.bone_parents), heads, scenario.aims, scenario.extra_rotations)
    pose = torch.zeros(body.n_bones, 3)
    for name, R in deltas.items():
        pose[body.bone_names.index(name)] = torch.as_tensor(matrix_to_rotvec(R), dtype=torch.float32)
    params.pose = pose
    return params


def _frame_camera(points_body: np.ndarray, yaw: float, size: int, rng: np.random.Generator):
    """World-from-body rigid map (R_g yaw about the vertical, translation T) and a camera framing the points."""
    Rg = rotvec_to_matrix([0.0, yaw, 0.0])
    p = points_body @ Rg.T
    lo, hi = p.min(0), p.max(0)
    c = (lo + hi) / 2
    half = (hi - lo) / 2
    tan = math.tan(math.radians(FOV_DEG) / 2)
    d = max(half[0], half[1]) / (tan * 0.86) + half[2]
    d *= rng.uniform(1.0, 1.08)
    T = np.array([0.0, 0.0, d]) - c  # the framed centre lands on the optical axis at depth d
    T[:2] += rng.uniform(-0.03, 0.03, 2)
    cam = Camera.from_fov(size, size, FOV_DEG)
    return Rg, T, cam


def _project(points: np.ndarray, cam: Camera) -> np.ndarray:
    z = np.maximum(points[:, 2], 1e-6)
    return np.stack([cam.fx * points[:, 0] / z + cam.cx, cam.fy * points[:, 1] / z + cam.cy], 1)


def generate_scene(
    scenario: str | Scenario,
    seed: int = 0,
    size: int = 512,
    keypoint_noise: KeypointNoise | None = None,
    n_human: int | None = None,
    n_object: int | None = None,
    render_backend: str = "auto",
) -> Scene:
    """Build, render and label one scene (deterministic in ``seed``)."""
    from stages.core.body import load_body_model
    from stages.core.geometry.contact import contact_vertices
    from stages.core.render import render

    sc = get_scenario(scenario) if isinstance(scenario, str) else scenario
    noise = keypoint_noise or KeypointNoise()
    rng = np.random.default_rng([seed, zlib.crc32(sc.name.encode())])  # different people across scenarios
    body = load_body_model("anny")

    # --- body, posed in the body frame
    shape = _phenotype(rng)
    params = pose_body(body, sc, shape)
    with torch.no_grad():
        out_b = body.forward(params)
    verts_b = out_b.vertices.double().numpy()
    parts = {p: body.part_vertices(p).numpy() for p in PARTS}

    # --- object
    kind, word, size_lo, size_hi = sc.object_kinds[int(rng.integers(0, len(sc.object_kinds)))]
    obj_size = tuple(float(v) for v in rng.uniform(size_lo, size_hi))
    if kind in ("sphere",):
        obj_size = (obj_size[0],) * 3
    if kind in ("cylinder", "bottle"):
        obj_size = (obj_size[0], obj_size[0], obj_size[2])
    spec = ObjectSpec(kind, obj_size)
    obj_local = build(spec)
    placed, obj_local = place_object(obj_local, verts_b, parts, sc.placement)
    if sc.aim_at_object:  # the person looks / points at the placed object (the caption says so)
        from stages.synth.posing import aim_at_point

        centre = np.asarray(placed.mesh.bounds, np.float64).mean(0)
        for bone, what in sc.aim_at_object:
            aim_at_point(body, params, bone, what, centre)
        with torch.no_grad():
            out_b = body.forward(params)
        verts_b = out_b.vertices.double().numpy()
    obj_texture = random_texture(rng)

    # --- camera, world transform
    yaw = math.radians(rng.uniform(-25, 25))
    Rg, T, cam = _frame_camera(np.concatenate([verts_b, np.asarray(placed.mesh.vertices)]), yaw, size, rng)
    params.global_orient = torch.as_tensor(matrix_to_rotvec(Rg), dtype=torch.float32)
    params.transl = torch.as_tensor(T, dtype=torch.float32)  # root joint is at the body-frame origin
    with torch.no_grad():
        out = body.forward(params)
    verts_w = out.vertices.double().numpy()
    faces = body.faces.numpy()
    R_obj_w = Rg @ placed.R
    t_obj_w = Rg @ placed.t + T
    canon, center, s = canonicalize(obj_local)
    obj_world = obj_local.copy()
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R_obj_w, t_obj_w
    obj_world.apply_transform(M)
    pose = {"R": R_obj_w.tolist(), "t": (R_obj_w @ center + t_obj_w).tolist(), "s": s,
            "convention": "x_world = s * R @ x_canon + t"}

    # --- appearance and render
    human_colors = _human_texture(body, out_b.rest_vertices.double().numpy(), rng)
    n_h = n_human or int(HUMAN_SPLATS_512 * (size / 512) ** 2) + 4000
    mask_faces = body.sample_face_mask.numpy()
    g_h = surface_gaussians(verts_w, faces[mask_faces], n_h, colors=human_colors, scale_factor=SPLAT_SCALE, seed=seed)
    area_o = float(obj_world.area)
    n_o = n_object or int(np.clip(area_o / 1.8 * n_h, 1500, 150_000))
    g_o = surface_gaussians(np.asarray(obj_world.vertices), np.asarray(obj_world.faces), n_o, color_fn=obj_texture,
                            color_points=np.asarray(obj_local.vertices), scale_factor=SPLAT_SCALE, seed=seed + 1)
    floor_y = float(verts_w[:, 1].max())
    bg = procedural_background(size, size, cam.K.numpy(), floor_y, rng)
    g = Gaussians.cat([g_h, g_o])
    groups = torch.cat([torch.zeros(len(g_h), dtype=torch.int64), torch.ones(len(g_o), dtype=torch.int64)])
    with torch.no_grad():
        r = render(g, torch.eye(4), cam.K, size, size, background=torch.as_tensor(bg), groups=groups, n_groups=2,
                   backend=render_backend)
    image = r.rgb.clamp(0, 1).numpy().astype(np.float32)
    human_mask = r.group_alpha[0].numpy() > 0.5
    object_mask = r.group_alpha[1].numpy() > 0.5

    # --- keypoints (GT projection, noise, dropout)
    with torch.no_grad():
        kp3 = body.keypoints(out).double().numpy()  # (65, 3) WHOLEBODY: COCO-17, feet, hands
    kp_gt = _project(kp3, cam)
    scale = size / 512.0
    # the COCO-17 rows draw first, as they did before the feet and hands existed (same scenes)
    n = BODY_ROWS.stop
    kp, conf = np.empty_like(kp_gt), np.empty(len(kp_gt))
    for rows in (BODY_ROWS, slice(n, len(kp_gt))):
        m = len(kp_gt[rows])
        kp[rows] = kp_gt[rows] + rng.normal(0, noise.sigma_px * scale, (m, 2))
        conf[rows] = rng.uniform(0.6, 1.0, m)
        conf[rows][rng.random(m) < noise.dropout] = 0.0
    if not noise.hands_and_feet:
        conf[n:] = 0.0
    outside = (kp[:, 0] < 0) | (kp[:, 1] < 0) | (kp[:, 0] >= size) | (kp[:, 1] >= size)
    conf[outside] = 0.0
    keypoints = np.concatenate([kp, conf[:, None]], 1)

    contact = contact_vertices(verts_w, (np.asarray(obj_world.vertices), np.asarray(obj_world.faces)), CONTACT_THRESH)
    human_mesh = trimesh.Trimesh(verts_w, faces, process=False)
    info = {
        "scenario": sc.name, "contact_scenario": sc.contact, "seed": seed, "size": size,
        "object_kind": kind, "object_word": word, "object_size": list(spec.size), "yaw_deg": math.degrees(yaw),
        "shape": shape.tolist(), "min_distance_m": placed.min_distance, "n_contact_vertices": int(contact.sum()),
        "n_gaussians": [len(g_h), len(g_o)], "keypoint_noise": {"sigma_px": noise.sigma_px, "dropout": noise.dropout},
        "render_backend": r.backend, "generator_version": GENERATOR_VERSION,
    }
    return Scene(
        scenario=sc.name, seed=seed, image=image, background=bg, camera=cam, human_mask=human_mask,
        object_mask=object_mask, human_mesh=human_mesh, object_mesh=obj_world, object_canonical=canon,
        object_pose=pose, body_params=params, keypoints=keypoints, keypoints_gt=kp_gt, contact=contact,
        caption=sc.caption(word), info=info,
    )


def keypoints_json(scene: Scene) -> dict:
    """Keypoints file: ``{"format": "wholebody65", "names", "keypoints": [[x, y, conf] x 65], width, height}``
    (rows: ``stages.core.body.WHOLEBODY``)."""
    from stages.core.body import WHOLEBODY

    return {"format": "wholebody65", "names": list(WHOLEBODY), "keypoints": scene.keypoints.round(2).tolist(),
            "width": scene.camera.width, "height": scene.camera.height, "source": "tehor synth (GT + noise)"}


def write_scene(scene: Scene, folder: Path) -> Path:
    """Write the scene's files (module docstring) into ``folder`` (created); returns it."""
    from stages.core.imageio import write_mask, write_rgb

    folder = Path(folder)
    (folder / "gt").mkdir(parents=True, exist_ok=True)
    (folder / "masks").mkdir(exist_ok=True)
    write_rgb(folder / "input.png", scene.image)
    write_rgb(folder / "gt" / "background.png", scene.background)
    (folder / "camera.json").write_text(json.dumps(scene.camera.to_dict() | {"source": "synth"}, indent=2) + "\n")
    (folder / "caption.json").write_text(json.dumps(scene.caption, indent=2) + "\n")
    write_mask(folder / "masks" / "human.png", scene.human_mask)
    write_mask(folder / "masks" / "object.png", scene.object_mask)
    (folder / "keypoints.json").write_text(json.dumps(keypoints_json(scene), indent=2) + "\n")
    scene.object_canonical.export(folder / "object_template.obj")
    scene.human_mesh.export(folder / "gt" / "human_mesh.obj")
    scene.object_mesh.export(folder / "gt" / "object_mesh.obj")
    scene.body_params.save(folder / "gt" / "body.npz")
    (folder / "gt" / "object_pose.json").write_text(json.dumps(scene.object_pose, indent=2) + "\n")
    np.save(folder / "gt" / "human_contact.npy", scene.contact)
    (folder / "gt" / "scene.json").write_text(json.dumps(scene.info | {"caption": scene.caption}, indent=2) + "\n")
    (folder / "gt" / "meta.json").write_text(json.dumps(gt_meta(scene), indent=2) + "\n")
    return folder


def gt_meta(scene: Scene) -> dict:
    """``gt/meta.json`` as ``tehor evaluate --gt`` reads it (stages/evaluate/gt.py)."""
    from stages.core.body import load_body_model

    body = load_body_model("anny")
    with torch.no_grad():
        pelvis = body.forward(scene.body_params).joints[body.joint_index("pelvis")].double().numpy()
    return {"pelvis": pelvis.tolist(), "dataset": "tehor-synth", "sample": f"{scene.scenario}-s{scene.seed}",
            "category": scene.info["object_word"], "contact": bool(scene.contact.any()),
            "scenario_contact": scene.info["contact_scenario"]}
