"""Dataset adapters: Open3DHOI / BEHAVE sample folders (built here) -> workspaces with gt/."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from PIL import Image
from typer.testing import CliRunner

from stages.base import BackendUnavailable, UsageError
from stages.evaluate.datasets import import_sample
from tehor_cli.app import app


def _scene():
    human = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    human.apply_translation((0, 0, 3))
    box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    box.apply_translation((0.38, 0, 3))
    return human, box


def open3dhoi_sample(root, with_vertices=True):
    s = root / "o3d_0001"
    s.mkdir()
    Image.new("RGB", (64, 48), (200, 10, 10)).save(s / "image.jpg")
    Image.new("L", (64, 48), 255).save(s / "person_mask.png")
    Image.new("L", (64, 48), 0).save(s / "object_mask.png")
    human, box = _scene()
    d = {"betas": [0.0] * 10, "global_orient": [0, 0, 0], "transl": [0, 0, 3], "focal": [100.0, 100.0],
         "princpt": [32, 24], "category": "box"}
    if with_vertices:
        d |= {"vertices": human.vertices.tolist(), "faces": human.faces.tolist(), "pelvis": [0, 0, 3]}
    (s / "smplx_parameters.json").write_text(json.dumps(d))
    box.export(s / "object_mesh.obj")
    return s


def test_open3dhoi_adapter_and_evaluate_against_itself(tmp_path):
    s = open3dhoi_sample(tmp_path)
    ws = import_sample("open3dhoi", s, tmp_path / "ws")
    meta = json.loads((ws / "gt/meta.json").read_text())
    assert meta["dataset"] == "open3dhoi" and meta["contact"] is True and meta["pelvis"] == [0, 0, 3]
    cam = json.loads((ws / "camera.json").read_text())
    assert (cam["fx"], cam["cx"], cam["width"]) == (100.0, 32.0, 64)
    assert (ws / "masks/human.png").is_file() and (ws / "input.png").is_file()
    # a "prediction" equal to the GT scores perfectly through WS/gt (the default GT folder)
    (ws / "mesh").mkdir()
    human, box = _scene()
    human.export(ws / "mesh/human_mesh.obj")
    box.export(ws / "mesh/object_mesh.obj")
    r = CliRunner().invoke(app, ["evaluate", str(ws), "--samples", "500"])
    assert r.exit_code == 0, r.output
    e = json.loads((ws / "eval.json").read_text())
    assert e["cd_human_cm"] < 1e-3 and e["contact_f1"] == 1.0 and e["meta"]["category"] == "box"
    with pytest.raises(UsageError, match="already holds"):
        import_sample("open3dhoi", s, ws)


def test_open3dhoi_without_smplx_files_says_so(tmp_path):
    s = open3dhoi_sample(tmp_path, with_vertices=False)
    with pytest.raises(BackendUnavailable, match="SMPL-X"):
        import_sample("open3dhoi", s, tmp_path / "ws")
    r = CliRunner().invoke(app, ["evaluate", str(tmp_path / "ws2"), "--import", "open3dhoi", "--sample", str(s)])
    assert r.exit_code == 3 and "--smplx-dir" in r.output


def test_behave_adapter(tmp_path):
    f = tmp_path / "Date01_Sub01_box/t0003.000"
    (f / "person/fit02").mkdir(parents=True)
    (f / "boxlarge/fit01").mkdir(parents=True)
    Image.new("RGB", (64, 48)).save(f / "k1.color.jpg")
    Image.new("L", (64, 48), 255).save(f / "k1.person_mask.jpg")
    human, box = _scene()
    human.export(f / "person/fit02/person_fit.ply")
    box.export(f / "boxlarge/fit01/boxlarge_fit.ply")
    r = CliRunner().invoke(app, ["evaluate", str(tmp_path / "ws"), "--import", "behave", "--sample", str(f)])
    assert r.exit_code == 0, r.output
    meta = json.loads((tmp_path / "ws/gt/meta.json").read_text())
    assert meta["object"] == "boxlarge" and meta["sample"] == "Date01_Sub01_box/t0003.000"
    gt = trimesh.load(tmp_path / "ws/gt/human_mesh.ply", process=False)
    np.testing.assert_allclose(gt.vertices, human.vertices, atol=1e-6)
    Image.new("RGB", (64, 48)).save(f / "k2.color.jpg")
    with pytest.raises(UsageError, match="--calib"):
        import_sample("behave", f, tmp_path / "ws3", kinect="k2")
    calib = tmp_path / "k2.json"
    calib.write_text(json.dumps({"R": [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], "t": [0.5, 0, 0]}))
    ws3 = import_sample("behave", f, tmp_path / "ws3", kinect="k2", calib=calib)
    gt3 = trimesh.load(ws3 / "gt/human_mesh.ply", process=False)
    np.testing.assert_allclose(gt3.vertices, human.vertices @ np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]]).T
                               + [0.5, 0, 0], atol=1e-6)
    with pytest.raises(UsageError, match="not a BEHAVE frame"):
        import_sample("behave", tmp_path, tmp_path / "ws4")
