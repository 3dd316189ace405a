"""Synthetic scene generator: meshes, textures, posing, placement, and one rendered scene's GT."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh

from stages.synth.meshes import KINDS, ObjectSpec, build, canonicalize, is_closed_parts
from stages.synth.placement import OBJECT_TO_BODY, place_object, signed_distance
from stages.synth.posing import align, matrix_to_rotvec, rotvec_to_matrix, solve_pose
from stages.synth.recipes import CONTACT, LIMBS, NON_CONTACT, SCENARIOS, Placement, get_scenario
from stages.synth.textures import PATTERNS, Texture, value_noise


@pytest.mark.parametrize("kind", KINDS)
def test_meshes_closed_and_sized(kind):
    size = (0.3, 0.2, 0.5) if kind not in ("sphere",) else (0.2, 0.2, 0.2)
    m = build(ObjectSpec(kind, size))
    assert is_closed_parts(m)
    lo, hi = m.bounds
    assert abs(lo[2]) < 1e-9  # stands on z = 0
    np.testing.assert_allclose(hi[2] - lo[2], size[2], rtol=1e-6)
    canon, center, s = canonicalize(m)
    np.testing.assert_allclose(np.linalg.norm(canon.extents), 1.0, rtol=1e-9)
    np.testing.assert_allclose(canon.vertices * s + center, m.vertices, atol=1e-12)


def test_unknown_kind_message():
    with pytest.raises(ValueError, match="choose one of"):
        build(ObjectSpec("teapot", (1, 1, 1)))


@pytest.mark.parametrize("pattern", PATTERNS)
def test_textures_deterministic_and_in_range(pattern):
    pts = np.random.default_rng(0).uniform(-1, 1, (500, 3))
    t = Texture(pattern, (0.9, 0.1, 0.1), (0.1, 0.1, 0.9), period=0.2, seed=3)
    a, b = t(pts), t(pts)
    assert a.shape == (500, 3) and a.dtype == np.float32
    assert (a >= 0).all() and (a <= 1).all()
    np.testing.assert_array_equal(a, b)
    if pattern != "solid":
        assert a.std(0).max() > 0.05  # actually patterned


def test_value_noise_smooth_and_bounded():
    p = np.linspace(0, 3, 301)[:, None] * np.array([[1.0, 0.3, 0.7]])
    n = value_noise(p, seed=1)
    assert (n >= 0).all() and (n <= 1).all()
    assert np.abs(np.diff(n)).max() < 0.1  # continuous at this sampling


def test_rotation_helpers():
    rng = np.random.default_rng(0)
    for _ in range(20):
        v = rng.normal(size=3)
        v *= rng.uniform(0.01, 3.1) / np.linalg.norm(v)
        np.testing.assert_allclose(matrix_to_rotvec(rotvec_to_matrix(v)), v, atol=1e-7)
        a, b = rng.normal(size=3), rng.normal(size=3)
        R = align(a, b)
        np.testing.assert_allclose(R @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-9)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    R = align([1, 0, 0], [-1, 0, 0])
    np.testing.assert_allclose(R @ np.array([1, 0, 0]), [-1, 0, 0], atol=1e-9)


def test_recipes_complete():
    assert set(CONTACT) == {"hold-right-hand", "hold-both-hands", "sit-on", "foot-on-ball", "carry-on-shoulder"}
    assert set(NON_CONTACT) == {"look-at", "point-at", "reach-toward", "about-to-catch", "stand-next-to"}
    from stages.core.body.vocabulary import PARTS

    for s in SCENARIOS.values():
        assert set(s.aims) <= set(LIMBS)
        assert all(p in PARTS for p in s.contact_parts + s.placement.parts)
        cap = s.caption("thing")
        assert "thing" in cap["description"] and cap["object"] == "thing"
        assert bool(cap["contact"]) == s.contact
    with pytest.raises(ValueError, match="choose one of"):
        get_scenario("juggling")


@pytest.fixture(scope="module")
def body():
    from stages.core.body import load_body_model

    return load_body_model("anny")


def test_solved_aims_reach_their_directions(body):
    """The posing solver's composition rule matches the body model's forward kinematics."""
    from stages.synth.scene import pose_body

    for name in ("hold-both-hands", "sit-on", "point-at"):
        sc = get_scenario(name)
        params = pose_body(body, sc, np.full(6, 0.5, dtype=np.float32))
        with torch.no_grad():
            j = body.forward(params).joints.double().numpy()
        for limb, d in sc.aims.items():
            bone, tip = LIMBS[limb]
            v = j[body.bone_names.index(tip)] - j[body.bone_names.index(bone)]
            cos = float(v @ np.asarray(d) / np.linalg.norm(v) / np.linalg.norm(d))
            assert cos > 0.999, (name, limb, cos)


def test_solve_pose_rejects_unknown_names(body):
    heads = np.zeros((body.n_bones, 3))
    with pytest.raises(ValueError, match="unknown limb"):
        solve_pose(body.bone_names, np.array(body.bone_parents), heads, {"tail": (0, 1, 0)})


def _posed_vertices(body, scenario):
    from stages.synth.scene import pose_body

    params = pose_body(body, get_scenario(scenario), np.full(6, 0.5, dtype=np.float32))
    with torch.no_grad():
        return body.forward(params).vertices.double().numpy()


def test_touch_placement_touches_without_penetrating(body):
    from stages.core.body.vocabulary import PARTS

    v = _posed_vertices(body, "hold-right-hand")
    parts = {p: body.part_vertices(p).numpy() for p in PARTS}
    obj = build(ObjectSpec("bottle", (0.08, 0.08, 0.25)))
    pl = get_scenario("hold-right-hand").placement
    placed, _ = place_object(obj, v, parts, pl)
    d = signed_distance(v, placed.mesh)
    assert d.min() > 0  # no body vertex inside
    assert d.min() < pl.gap + 1e-3  # touching
    hand = d[parts["right hand"]]
    assert hand.min() < 0.01  # the hand is what touches
    np.testing.assert_allclose(placed.mesh.vertices, obj.vertices @ placed.R.T + placed.t, atol=1e-9)


def test_free_placement_keeps_clearance(body):
    from stages.core.body.vocabulary import PARTS

    v = _posed_vertices(body, "stand-next-to")
    parts = {p: body.part_vertices(p).numpy() for p in PARTS}
    pl = Placement(mode="free", parts=("hips",), offset=(0.0, 0.0, 0.0), on_floor=True, clearance=0.2)
    placed, _ = place_object(build(ObjectSpec("box", (0.3, 0.3, 0.3))), v, parts, pl)
    d = signed_distance(v, placed.mesh)
    assert d.min() >= 0.2 - 1e-6
    assert abs(placed.mesh.vertices[:, 1].max() - v[:, 1].max()) < 1e-6  # on the floor (y down)


def test_object_to_body_frame_is_a_rotation():
    np.testing.assert_allclose(OBJECT_TO_BODY @ OBJECT_TO_BODY.T, np.eye(3))
    assert np.isclose(np.linalg.det(OBJECT_TO_BODY), 1.0)
    np.testing.assert_allclose(OBJECT_TO_BODY @ [0, 0, 1], [0, -1, 0])  # object up -> body up (-y)


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory, body):
    from stages.synth.scene import generate_scene, write_scene

    scene = generate_scene("hold-right-hand", seed=3, size=128)
    folder = write_scene(scene, tmp_path_factory.mktemp("scene") / "s")
    return scene, folder


def test_scene_gt_is_consistent(small_scene, body):
    scene, folder = small_scene
    from stages.core.body import BodyParams
    from stages.core.geometry import contact_vertices
    from stages.object.pose import load_object_pose

    for rel in ("input.png", "camera.json", "caption.json", "masks/human.png", "masks/object.png", "keypoints.json",
                "object_template.obj", "gt/human_mesh.obj", "gt/object_mesh.obj", "gt/body.npz",
                "gt/object_pose.json", "gt/human_contact.npy", "gt/scene.json", "gt/meta.json"):
        assert (folder / rel).is_file(), rel
    # body params reproduce the GT mesh
    with torch.no_grad():
        v = body.forward(BodyParams.load(folder / "gt" / "body.npz")).vertices.double().numpy()
    gt_h = trimesh.load(folder / "gt" / "human_mesh.obj", process=False)
    np.testing.assert_allclose(v, gt_h.vertices, atol=1e-4)
    # the object pose maps the template onto the GT object mesh
    R, t, s = load_object_pose(folder / "gt" / "object_pose.json")
    tmpl = trimesh.load(folder / "object_template.obj", process=False)
    gt_o = trimesh.load(folder / "gt" / "object_mesh.obj", process=False)
    np.testing.assert_allclose(s * tmpl.vertices @ R.T + t, gt_o.vertices, atol=1e-5)
    # contact labels: the right hand touches, the 5 cm rule holds
    contact = np.load(folder / "gt" / "human_contact.npy")
    assert contact.sum() > 20
    np.testing.assert_array_equal(contact, contact_vertices(v, gt_o, 0.05))
    assert contact[body.part_vertices("right hand").numpy()].mean() > 0.2
    # masks are where the meshes project; the object is smaller than the human
    assert scene.human_mask.sum() > 500 and scene.object_mask.sum() > 10
    assert scene.object_mask.sum() < scene.human_mask.sum()
    assert not (scene.human_mask & scene.object_mask).any()
    cap = json.loads((folder / "caption.json").read_text())
    assert cap["contact"] == ["right hand"] and cap["object"] in cap["description"]


def test_masks_lie_on_the_mesh_silhouettes(small_scene):
    """The rendered edges are crisp: the masks (alpha > 0.5) fill the meshes' silhouettes and reach no further
    (generator v3's splats drew edges about 1 px outside the mesh: 4-8 % of a body's mask, 8-23 % of a box's)."""
    import cv2

    from stages.object.raster import silhouette

    scene, _ = small_scene
    K, h, w = scene.camera.K.numpy(), *scene.object_mask.shape
    sil = {name: silhouette(np.asarray(m.vertices), np.asarray(m.faces), K, w, h)
           for name, m in (("human", scene.human_mesh), ("object", scene.object_mesh))}
    union = scene.human_mask | scene.object_mask
    # cv2's silhouette is the pixel-centre one plus at most a 1-px rim, so it bounds the masks from outside ...
    for name, mask in (("human", scene.human_mask), ("object", scene.object_mask)):
        assert (mask & ~sil[name]).sum() <= 0.005 * mask.sum(), name
    # ... and its 1-px erosion lies inside them
    core = cv2.erode((sil["human"] | sil["object"]).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert (core & ~union).sum() <= 0.01 * core.sum()


def test_keypoints_project_onto_the_person(small_scene):
    scene, folder = small_scene
    kp = json.loads((folder / "keypoints.json").read_text())
    assert kp["format"] == "wholebody65" and len(kp["keypoints"]) == 65
    assert (np.asarray(kp["keypoints"])[17:, 2] > 0).mean() > 0.7  # feet and hands, with dropout
    gt = scene.keypoints_gt
    h = scene.human_mask
    ij = np.clip(np.round(gt).astype(int), 0, h.shape[0] - 1)
    on_person = h[ij[:, 1], ij[:, 0]]
    assert on_person.mean() > 0.7  # GT keypoints lie on the rendered person
    k = np.asarray(kp["keypoints"])
    kept = k[:, 2] > 0
    err = np.linalg.norm(k[kept, :2] - gt[kept], axis=1)
    assert 0 < err.mean() < 6  # noisy, but about sigma = 3 px * 128/512


def test_coco17_only_keypoints_keep_the_same_body_rows(small_scene):
    """KeypointNoise(hands_and_feet=False): a COCO-17 detector's file — the same 17 rows, the rest at confidence 0."""
    from stages.synth.scene import KeypointNoise, generate_scene

    scene, _ = small_scene
    body_only = generate_scene("hold-right-hand", seed=3, size=128, keypoint_noise=KeypointNoise(hands_and_feet=False))
    np.testing.assert_array_equal(body_only.keypoints[:17], scene.keypoints[:17])
    assert (body_only.keypoints[17:, 2] == 0).all() and (scene.keypoints[17:, 2] > 0).any()


def test_scene_is_deterministic(small_scene):
    from stages.synth.scene import generate_scene

    scene, _ = small_scene
    again = generate_scene("hold-right-hand", seed=3, size=128)
    np.testing.assert_allclose(again.image, scene.image, atol=1e-5)
    np.testing.assert_array_equal(again.keypoints, scene.keypoints)


def test_gt_scores_perfectly(small_scene):
    """The metric function gives the GT itself CD 0, contact F1 1 and no collision."""
    from stages.synth.metrics import score

    _, folder = small_scene
    gt_h = trimesh.load(folder / "gt" / "human_mesh.obj", process=False)
    gt_o = trimesh.load(folder / "gt" / "object_mesh.obj", process=False)
    m = score(gt_h, gt_o, folder / "gt")
    assert m["cd_human_cm"] < 0.5 and m["cd_object_cm"] < 0.5
    assert m["contact_f1"] == pytest.approx(1.0)
    assert m["collision_pct"] < 0.5
    moved = trimesh.Trimesh(gt_o.vertices + [0.0, 0.0, 0.2], gt_o.faces, process=False)
    worse = score(gt_h, moved, folder / "gt")
    assert worse["cd_object_cm"] > 20 * max(m["cd_object_cm"], 0.1)
    assert worse["contact_f1"] < 0.5


def test_scaled_samples_are_the_scaled_mesh_samples(small_scene):
    """best_object_depth's fast path (sample once, scale the points) against resampling each scaled mesh."""
    from stages.core.geometry import chamfer_cm
    from stages.core.geometry.sampling import sample_surface

    _, folder = small_scene
    gt_o = trimesh.load(folder / "gt" / "object_mesh.obj", process=False)
    gt_h = trimesh.load(folder / "gt" / "human_mesh.obj", process=False)
    pts = sample_surface(gt_o, n=10000, seed=0)[0]
    for k in (0.83, 1.0, 1.17):
        scaled = trimesh.Trimesh(k * gt_o.vertices, gt_o.faces, process=False)
        np.testing.assert_allclose(sample_surface(scaled, n=10000, seed=0)[0], k * pts, atol=1e-9)
        assert chamfer_cm(k * pts, gt_h) == pytest.approx(chamfer_cm(scaled, gt_h), abs=1e-9)


def test_best_object_depth_finds_the_depth_the_image_leaves_open(small_scene):
    """An object scaled about the camera (its image unchanged) is brought back to k = 1/scale; one moved
    sideways (which the image would show) is not explained by any depth; never above score's CD_object."""
    from stages.synth.metrics import best_object_depth, score

    _, folder = small_scene
    gt_h = trimesh.load(folder / "gt" / "human_mesh.obj", process=False)
    gt_o = trimesh.load(folder / "gt" / "object_mesh.obj", process=False)
    deeper = trimesh.Trimesh(1.1 * gt_o.vertices, gt_o.faces, process=False)
    best = best_object_depth(gt_h, deeper, folder / "gt")
    assert best["k"] == pytest.approx(1 / 1.1, abs=0.003)
    assert best["cd_object_cm"] < 0.5 < score(gt_h, deeper, folder / "gt")["cd_object_cm"]
    aside = trimesh.Trimesh(gt_o.vertices + [0.15, 0.0, 0.0], gt_o.faces, process=False)
    plain = score(gt_h, aside, folder / "gt")["cd_object_cm"]
    best = best_object_depth(gt_h, aside, folder / "gt")
    assert best["cd_object_cm"] <= plain + 1e-9
    assert best["cd_object_cm"] > 0.5 * plain


def test_body_distance_ratio_is_one_at_the_gt_and_follows_a_scaled_body(small_scene, body):
    """The GT body is at ratio 1; the same body scaled about the camera by k (same image) is at k."""
    from stages.synth.metrics import body_distance_ratio, body_mesh, body_root

    _, folder = small_scene
    root = body_root(folder / "gt" / "body.npz", body)
    np.testing.assert_array_equal(root, body_mesh(folder / "gt" / "body.npz", body)[1])  # joints alone, same root
    assert body_distance_ratio(root, folder / "gt", body) == pytest.approx(1.0)
    assert body_distance_ratio(1.08 * root, folder / "gt", body) == pytest.approx(1.08)
    assert body_distance_ratio(root + [0.3, 0.0, 0.0], folder / "gt", body) > 1.0


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_scenario_labels_match_its_caption(name, body):
    """Contact scenes touch with the captioned parts (and nothing penetrates); non-contact ones keep clear."""
    from stages.synth.placement import signed_distance
    from stages.synth.scene import generate_scene

    scene = generate_scene(name, seed=1, size=64)
    sc = get_scenario(name)
    assert scene.object_mask.any() and scene.human_mask.any()
    d = signed_distance(np.asarray(scene.human_mesh.vertices), scene.object_mesh)
    assert d.min() > -0.005  # no body vertex deeper than 5 mm inside the object
    if sc.contact:
        for part in sc.contact_parts:
            ids = body.part_vertices(part).numpy()
            assert scene.contact[ids].any(), (name, part)
    else:
        assert not scene.contact.any()
        assert d.min() > 0.05


@pytest.mark.parametrize("name", ["look-at", "point-at"])
def test_gaze_and_pointing_scenes_satisfy_their_text(name, body):
    """The GT of "looking at" / "pointing at" scenes satisfies the relation the caption states (the
    person's gaze / arm is aimed at the placed object), by the relation prior's own definitions."""
    import torch

    from stages.caption.relation_parser import relations_for_caption
    from stages.core.guidance import relations as rel
    from stages.synth.posing import body_axis
    from stages.synth.scene import generate_scene

    scene = generate_scene(name, seed=0, size=48)
    with torch.no_grad():
        out = body.forward(scene.body_params)
    centre = np.asarray(scene.object_mesh.bounds).mean(0)
    origin, d = body_axis(body, out, "gaze" if name == "look-at" else "point right")
    want = centre - origin
    assert np.degrees(np.arccos(d @ want / np.linalg.norm(want))) < 1.0
    P = scene.object_pose
    lo, hi = (torch.tensor(b, dtype=torch.float32) for b in scene.object_canonical.bounds)
    box = rel.object_box(lo, hi, torch.tensor(P["R"], dtype=torch.float32), torch.tensor(P["t"], dtype=torch.float32),
                         float(P["s"]))
    _, terms = rel.total_relation_loss(relations_for_caption(scene.caption), rel.relation_geometry(body, out, box))
    assert terms and all(float(v) < 1e-6 for v in terms.values()), terms
