"""init-object's depth cues (stages/object/depth_cues.py): the floor plane, the occlusion test and
the mirrored-limb hypothesis, unit by unit and end to end on synthetic HOI scenes whose human is the
ground-truth body -- or that body with the holding arm flipped behind it, the depth ambiguity of a
2D keypoint fit that used to put a hand-held box half a metre behind the person."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
import trimesh
from typer.testing import CliRunner

from stages.object.depth_cues import floor_plane, floor_scale, mentions_floor, occlusion_violation

runner = CliRunner()


# ---- units ----------------------------------------------------------------------------------
def test_floor_scale_puts_the_lowest_point_on_the_floor():
    n, d = floor_plane(np.array([[0.0, 1.2, 3.0], [0.1, 0.4, 3.1]]), np.array([0.0, 2.0, 0.0]))
    np.testing.assert_allclose(n, [0, 1, 0])
    assert d == pytest.approx(1.2)
    obj = np.array([[0.0, 0.2, 1.0], [0.1, 0.3, 1.1]])  # its bottom (y = 0.3) is below the camera
    k = floor_scale(obj, n, d)
    assert k == pytest.approx(4.0)
    assert (k * obj @ n).max() == pytest.approx(d)
    assert floor_scale(np.array([[0.0, -0.2, 2.0]]), n, d) is None  # above the camera: never reaches the floor


def test_occlusion_violation_counts_contradicting_pixels():
    inf = np.inf
    human = np.array([[2.0, 2.0, inf, inf]])
    obj_mask = np.array([[True, False, True, False]])
    human_mask = np.array([[False, True, False, False]])
    in_front = np.array([[1.5, 1.5, 1.5, inf]])  # covers the visible human pixel 1: one violation of three
    behind = np.array([[2.5, 2.5, 2.5, inf]])  # hides behind the body at pixel 0 though that pixel shows it
    assert occlusion_violation(in_front, human, obj_mask, human_mask) == pytest.approx(1 / 3)
    assert occlusion_violation(behind, human, obj_mask, human_mask) == pytest.approx(1 / 3)
    assert occlusion_violation(np.array([[1.5, 2.5, 1.5, inf]]), human, obj_mask, human_mask) == 0.0


def test_mentions_floor():
    assert mentions_floor("A person is looking at a ball on the floor.")
    assert mentions_floor("a crate on the Ground")
    assert not mentions_floor("A person holds a flooring sample") and not mentions_floor(None)


# ---- end to end on synthetic scenes -----------------------------------------------------------
@pytest.fixture(scope="module")
def body():
    from stages.core.body import load_body_model

    return load_body_model("anny")


def _init_object(scene_dir, ws, human_params):
    """Workspace from a written synth scene with ``human_params`` as init-human's body; runs init-object."""
    from tehor_cli.app import app

    ws.mkdir()
    for rel in ("input.png", "camera.json"):
        (ws / rel).write_bytes((scene_dir / rel).read_bytes())
    cap = json.loads((scene_dir / "caption.json").read_text())
    (ws / "caption.json").write_text(json.dumps({"object": cap["object"], "holistic": cap["description"],
                                                 "contact": cap["contact"]}))
    (ws / "masks").mkdir()
    (ws / "masks/human.png").write_bytes((scene_dir / "masks/human.png").read_bytes())
    (ws / "human").mkdir()
    human_params.save(ws / "human/body.npz")
    r = runner.invoke(app, ["init-object", str(ws), "--mask", str(scene_dir / "masks/object.png"),
                            "--mesh", str(scene_dir / "object_template.obj"), "--gaussians", "500",
                            "--rotations", "128", "--refine-steps", "2"])
    assert r.exit_code == 0, r.output
    return json.loads((ws / "object/pose.json").read_text())


def _centre_error(pose: dict, scene_dir) -> float:
    gt = json.loads((scene_dir / "gt/object_pose.json").read_text())
    return float(np.linalg.norm(np.asarray(pose["t"]) - np.asarray(gt["t"])))


def test_flipped_holding_arm_still_puts_the_box_in_front(tmp_path, body):
    """A keypoint fit may bend the holding forearm backward (same 2D picture): the box is in front of the
    torso in the image, so the occlusion test picks the mirrored contact depth, not the hand's."""
    from stages.core.body import BodyParams
    from stages.synth.recipes import BACK, DOWN, RIGHT, get_scenario, mix
    from stages.synth.scene import generate_scene, pose_body, write_scene

    scene_dir = write_scene(generate_scene("hold-right-hand", seed=0, size=128), tmp_path / "scene")
    gt = BodyParams.load(scene_dir / "gt/body.npz")
    sc = get_scenario("hold-right-hand")
    flipped = dataclasses.replace(sc, aims={**sc.aims, "right forearm": mix((1, BACK), (0.15, DOWN), (0.1, RIGHT))})
    params = pose_body(body, flipped, gt.shape.numpy())
    params.global_orient, params.transl = gt.global_orient, gt.transl
    with torch.no_grad():
        hand_z = float(body.forward(params).vertices[body.part_vertices("right hand"), 2].mean())
    gt_t = np.asarray(json.loads((scene_dir / "gt/object_pose.json").read_text())["t"])
    assert hand_z > gt_t[2] + 0.3  # the flipped hand is far behind the true box: the old contact tie's answer

    pose = _init_object(scene_dir, tmp_path / "ws", params)
    assert pose["depth_source"].startswith("mirrored contact"), pose["depth_source"]
    assert _centre_error(pose, scene_dir) < 0.15


def test_object_on_the_floor_sits_on_the_floor(tmp_path, body):
    """No contact, "on the floor" in the caption: the depth comes from the floor under the human's feet."""
    from stages.core.body import BodyParams
    from stages.synth.scene import generate_scene, write_scene

    scene_dir = write_scene(generate_scene("look-at", seed=0, size=128), tmp_path / "scene")
    pose = _init_object(scene_dir, tmp_path / "ws", BodyParams.load(scene_dir / "gt/body.npz"))
    assert pose["depth_source"] == "floor"
    assert _centre_error(pose, scene_dir) < 0.1
    obj = trimesh.load(scene_dir / "gt/object_mesh.obj", force="mesh")
    assert _centre_error(pose, scene_dir) < 0.2 * float(np.linalg.norm(obj.extents))


def test_near_relation_pulls_the_size_prior_depth_toward_the_nearest_hand():
    """No contact, "reaching toward": depth = the geometric mean of the size-prior depth and the nearer hand's."""
    from stages.object.depth import HumanDepth
    from stages.object.depth_cues import choose_depth
    from stages.object.primitives import primitive_mesh

    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    hand = trimesh.creation.icosphere(1, radius=0.05)
    left = np.asarray(hand.vertices) + [0.5, 0.0, 3.0]  # projects far from the object
    right = np.asarray(hand.vertices) + [0.0, 0.0, 3.0]  # projects onto it
    verts = np.concatenate([left, right])
    faces = np.concatenate([hand.faces, hand.faces + len(left)])
    n = len(left)
    human = HumanDepth(verts, faces, np.zeros(0, np.int64), root=np.array([0.0, 0.0, 3.0]),
                       near_vertices={"left hand": np.arange(n), "right hand": np.arange(n, 2 * n)})
    box = primitive_mesh("box")
    obj = 0.3 * np.asarray(box.vertices) + [0.0, 0.0, 2.0]
    choice = choose_depth(obj, np.asarray(box.faces), K, np.ones((100, 100), bool), None, human, 2.0)
    assert choice.source == "size prior + near right hand"
    assert choice.k * 2.0 == pytest.approx(np.sqrt(2.0 * 3.0), rel=1e-3)
    far = HumanDepth(verts, faces, np.zeros(0, np.int64))  # no relation parts: the size prior stays
    assert choose_depth(obj, np.asarray(box.faces), K, np.ones((100, 100), bool), None, far, 2.0).k == 1.0
