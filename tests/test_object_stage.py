"""`tehor init-object` end to end through the CLI on the synthetic fixture, its flags and its errors."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from stages.core.imageio import read_mask, write_mask, write_rgb
from stages.core.mesh_io import load_mesh, save_mesh
from stages.object.fixture import jittered_box, make_object_scene
from stages.object.pose import load_object_pose, rotation_error_deg
from stages.object.raster import mask_iou

runner = CliRunner()


def _cli(*args):
    from tehor_cli.app import app

    return runner.invoke(app, [str(a) for a in args])


def _workspace(tmp_path, seed=3, caption=None):
    sc = make_object_scene(seed)
    ws = tmp_path / "ws"
    ws.mkdir()
    write_rgb(ws / "input.png", sc.image)
    K = sc.K
    h, w = sc.mask.shape
    (ws / "camera.json").write_text(json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2],
                                                "width": w, "height": h, "source": "test"}))
    if caption is not None:
        (ws / "caption.json").write_text(json.dumps(caption))
    save_mesh(sc.mesh, tmp_path / "object.obj")
    return ws, sc


def test_bbox_grabcut_with_true_mesh_recovers_pose(tmp_path):
    ws, sc = _workspace(tmp_path, caption={"object": "box", "holistic": "", "contact": []})
    box = jittered_box(sc.mask, 0.1, seed=11)
    r = _cli("init-object", ws, "--bbox", ",".join(map(str, box)), "--mesh", tmp_path / "object.obj", "--size-m", sc.s,
             "--gaussians", 3000)
    assert r.exit_code == 0, r.output
    for rel in ("masks/object.png", "object/gaussians.ply", "object/pose.json", "object/preview.png", "object/mesh.obj"):
        assert (ws / rel).is_file(), rel
    assert mask_iou(read_mask(ws / "masks/object.png"), sc.mask) > 0.8
    R, t, s = load_object_pose(ws / "object/pose.json")
    assert rotation_error_deg(R, sc.R) < 30
    assert abs(s - sc.s) < 1e-6 or json.loads((ws / "object/pose.json").read_text())["depth_source"] != "size prior"
    assert np.abs(t - sc.t).max() < 0.1 * sc.t[2]
    from stages.core.ply import read_ply

    g = read_ply(ws / "object/gaussians.ply")
    assert len(g) == 3000
    canon = load_mesh(ws / "object/mesh.obj")
    assert abs(np.linalg.norm(np.ptp(canon.vertices, axis=0)) - 1) < 1e-4
    # up to date: the second run is skipped
    r2 = _cli("init-object", ws, "--bbox", ",".join(map(str, box)), "--mesh", tmp_path / "object.obj", "--size-m", sc.s,
              "--gaussians", 3000)
    assert r2.exit_code == 0 and "up to date" in r2.output.lower(), r2.output


def test_auto_primitive_from_caption_with_mask_file(tmp_path):
    ws, sc = _workspace(tmp_path, caption={"object": "soccer ball", "holistic": "", "contact": []})
    write_mask(tmp_path / "mask.png", sc.mask)
    r = _cli("init-object", ws, "--mask", tmp_path / "mask.png", "--gaussians", 500, "--refine-steps", 0)
    assert r.exit_code == 0, r.output
    rec = json.loads((ws / "manifest.json").read_text())["stages"]["init-object"]
    assert "primitive:sphere" in json.dumps(rec)
    canon = load_mesh(ws / "object/mesh.obj")
    np.testing.assert_allclose(np.ptp(canon.vertices, axis=0), 1 / np.sqrt(3), rtol=0.02)
    R, t, s = load_object_pose(ws / "object/pose.json")
    assert abs(s - 0.38) < 1e-6  # the table's soccer-ball size sets the depth
    assert read_mask(ws / "masks/object.png").sum() == sc.mask.sum()


def test_external_command_generator(tmp_path):
    ws, sc = _workspace(tmp_path)
    gen = tmp_path / "gen.py"
    gen.write_text("import sys, trimesh\nfrom PIL import Image\nImage.open(sys.argv[1]).load()\n"
                   "trimesh.creation.box(extents=[1, 2, 3]).export(sys.argv[2])\n")
    write_mask(tmp_path / "mask.png", sc.mask)
    cmd = f"{sys.executable} {gen} {{image}} {{out}}"
    r = _cli("init-object", ws, "--mask", tmp_path / "mask.png", "--command", cmd, "--gaussians", 500, "--refine-steps", 0)
    assert r.exit_code == 0, r.output
    canon = load_mesh(ws / "object/mesh.obj")
    ext = np.ptp(canon.vertices, axis=0)
    np.testing.assert_allclose(ext / ext[0], [1, 2, 3], rtol=1e-4)
    assert (ws / "object/object_image.png").is_file()
    assert not (ws / "object/.generator").exists()
    bad = _cli("init-object", ws, "--mask", tmp_path / "mask.png", "--command", f"{sys.executable} -c 'import sys; sys.exit(3)' {{out}}",
               "--force")
    assert bad.exit_code == 1 and "status 3" in bad.output


def test_human_contact_ties_the_depth(tmp_path):
    import torch

    from stages.core.body import load_body_model

    body = load_body_model("anny")
    params = body.default_params()
    params.transl = torch.tensor([0.0, 0.0, 3.0])
    ws, sc = _workspace(tmp_path, caption={"object": "box", "holistic": "", "contact": ["right hand"]})
    (ws / "human").mkdir()
    params.save(ws / "human/body.npz")
    hand_z = float(body.forward(params).vertices[body.part_vertices("right hand"), 2].mean())
    write_mask(tmp_path / "mask.png", sc.mask)
    r = _cli("init-object", ws, "--mask", tmp_path / "mask.png", "--mesh", tmp_path / "object.obj", "--gaussians", 500,
             "--refine-steps", 2)
    assert r.exit_code == 0, r.output
    pose = json.loads((ws / "object/pose.json").read_text())
    assert pose["depth_source"] == "human contact"
    assert abs(pose["t"][2] - hand_z) < 0.05 * hand_z


def test_near_relation_depth_cue_and_its_switch(tmp_path):
    """"reaching toward" (no contact): the size-prior depth is pulled toward the hand; --relation off ignores it."""
    import torch

    from stages.core.body import load_body_model

    body = load_body_model("anny")
    params = body.default_params()
    params.transl = torch.tensor([0.0, 0.0, 3.0])
    caption = {"object": "box", "holistic": "A person is reaching toward a box.", "contact": [],
               "relations": [{"relation": "reaching toward", "subject": ["right hand"], "confidence": 1.0}]}
    ws, sc = _workspace(tmp_path, caption=caption)
    (ws / "human").mkdir()
    params.save(ws / "human/body.npz")
    write_mask(tmp_path / "mask.png", sc.mask)
    base = ["init-object", ws, "--mask", tmp_path / "mask.png", "--mesh", tmp_path / "object.obj", "--gaussians", 500,
            "--refine-steps", 0]
    r = _cli(*base)
    assert r.exit_code == 0, r.output
    near = json.loads((ws / "object/pose.json").read_text())
    r = _cli(*base, "--relation", "off")
    assert r.exit_code == 0, r.output
    off = json.loads((ws / "object/pose.json").read_text())
    assert near["depth_source"] == "size prior + near right hand"
    assert off["depth_source"] == "size prior"
    assert abs(near["t"][2] - off["t"][2]) > 0.01


@pytest.mark.parametrize(
    "args, code, text",
    [
        ([], 2, "--bbox"),
        (["--bbox", "1,2,3"], 2, "four numbers"),
        (["--bbox", "500,500,600,600"], 2, "outside"),
        (["--bbox", "10,10,100,100", "--primitive", "cone"], 2, "--primitive cone"),
        (["--bbox", "10,10,100,100", "--primitive", "box", "--mesh", "{tmp}/object.obj"], 2, "only one"),
        (["--dino-model", "d"], 2, "both"),
        (["--bbox", "10,10,100,100", "--rotations", "10"], 2, "at least 64"),
        (["--bbox", "10,10,100,100", "--size-m", "-1"], 2, "> 0"),
        (["--dino-model", "nodir", "--sam-model", "nodir"], 3, "not a folder"),
        (["--bbox", "10,10,100,100", "--depth-model", "nodir"], 3, "not a folder"),
        (["--bbox", "10,10,100,100", "--backend", "depth"], 2, "--depth-model"),
        (["--bbox", "10,10,100,100", "--relation", "on"], 2, "--relation on"),
    ],
)
def test_usage_errors_are_one_line(tmp_path, args, code, text):
    ws, _ = _workspace(tmp_path)
    r = _cli("init-object", ws, *[a.replace("{tmp}", str(tmp_path)) for a in args])
    assert r.exit_code == code, r.output
    assert text in r.output and "Traceback" not in r.output
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and text in errors[0]


def test_bad_mesh_and_mask_files(tmp_path):
    ws, sc = _workspace(tmp_path)
    pts = tmp_path / "points.ply"
    trimesh.PointCloud(np.random.rand(10, 3)).export(str(pts))
    r = _cli("init-object", ws, "--bbox", "40,40,150,150", "--mesh", pts)
    assert r.exit_code == 2 and "no faces" in r.output
    write_mask(tmp_path / "small.png", np.ones((10, 10), bool))
    r = _cli("init-object", ws, "--mask", tmp_path / "small.png")
    assert r.exit_code == 2 and "differs" in r.output
    write_mask(tmp_path / "empty.png", np.zeros(sc.mask.shape, bool))
    r = _cli("init-object", ws, "--mask", tmp_path / "empty.png")
    assert r.exit_code == 2 and "empty" in r.output
    (ws / "camera.json").unlink()
    r = _cli("init-object", ws, "--bbox", "40,40,150,150")
    assert r.exit_code == 2 and "camera.json" in r.output


def test_large_mesh_is_kept_for_export_and_decimated_for_search(tmp_path):
    ws, sc = _workspace(tmp_path)
    big = trimesh.creation.icosphere(subdivisions=6)  # 81920 faces > the 50k view / 1.5k search budgets
    save_mesh(big, tmp_path / "big.ply")
    write_mask(tmp_path / "mask.png", sc.mask)
    r = _cli("init-object", ws, "--mask", tmp_path / "mask.png", "--mesh", tmp_path / "big.ply", "--gaussians", 500,
             "--refine-steps", 0, "--rotations", 64)
    assert r.exit_code == 0, r.output
    assert len(load_mesh(ws / "object/mesh.obj").faces) == 81920
    assert json.loads((ws / "object/pose.json").read_text())["mask_iou"] > 0.5


def test_textured_glb_mesh_is_kept_textured_and_colours_the_gaussians(tmp_path):
    from PIL import Image

    from stages.core.ply import read_ply

    ws, sc = _workspace(tmp_path)
    box = trimesh.creation.box(extents=[0.4, 0.3, 0.2])
    # a texture that is red on its left half and green on its right half (in uv)
    tex = np.zeros((16, 16, 3), np.uint8)
    tex[:, :8] = [230, 20, 20]
    tex[:, 8:] = [20, 230, 20]
    uv = np.stack([(box.vertices[:, 0] > 0) * 0.5 + 0.25, np.full(len(box.vertices), 0.5)], axis=1)
    box.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(tex))
    box.export(str(tmp_path / "tex.glb"))
    write_mask(tmp_path / "mask.png", sc.mask)
    r = _cli("init-object", ws, "--mask", tmp_path / "mask.png", "--mesh", tmp_path / "tex.glb", "--gaussians", 800,
             "--refine-steps", 0, "--rotations", 64)
    assert r.exit_code == 0, r.output
    assert (ws / "object/mesh.glb").is_file() and not (ws / "object/mesh.obj").exists()
    g = read_ply(ws / "object/gaussians.ply")
    right = g.means[:, 0] > 0.05
    left = g.means[:, 0] < -0.05
    assert float(g.rgb[right, 1].mean()) > 0.7 and float(g.rgb[left, 0].mean()) > 0.7
