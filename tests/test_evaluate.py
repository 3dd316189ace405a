"""evaluate: metrics on closed-form scenes, alignment modes, the stage's eval.json, GT folder errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh

from stages.base import StageContext, UsageError
from stages.core.geometry import Similarity
from stages.evaluate.align import Shape
from stages.evaluate.gt import GroundTruth
from stages.evaluate.metrics import score_sample


def scene(offset=(0.0, 0.0, 3.0)):
    """A 'human' sphere (r = 0.3) and an 'object' box whose -x face is 2 cm inside the sphere."""
    human = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    box = trimesh.creation.box(extents=(0.2, 0.2, 0.2)).subdivide()
    box.apply_translation((0.3 + 0.1 - 0.02, 0.0, 0.0))
    human.apply_translation(offset)
    box.apply_translation(offset)
    return human, box


def gt_from(human, box, **meta):
    return GroundTruth(np.asarray(human.vertices), np.asarray(human.faces), np.asarray(box.vertices),
                       np.asarray(box.faces), meta=meta)


def test_perfect_prediction_after_root_alignment():
    human, box = scene()
    gt = gt_from(human, box, pelvis=[0.0, 0.0, 3.0])
    shift = np.array([0.1, -0.2, 0.5])  # the prediction is off by a translation; pelvis says how much
    ph = Shape(human.vertices + shift, human.faces)
    po = Shape(box.vertices + shift, box.faces)
    r = score_sample(ph, po, gt, align_mode="root", pred_pelvis=np.array([0.0, 0.0, 3.0]) + shift, n=2000)
    assert r["cd_human_cm"] == pytest.approx(0.0, abs=1e-6)
    assert r["cd_object_cm"] == pytest.approx(0.0, abs=1e-6)
    assert r["contact_f1"] == 1.0 and r["gt_has_contact"]
    # collision closed form: the box spans x in [0.28, 0.48], |y|, |z| < 0.1
    v = human.vertices - [0.0, 0.0, 3.0]
    inside = (v[:, 0] > 0.28) & (np.abs(v[:, 1]) < 0.1) & (np.abs(v[:, 2]) < 0.1)
    assert r["collision"] == pytest.approx(inside.mean())
    assert r["collision"] > 0
    conv = r["conventions"]
    assert "pelvis" in conv["alignment"]["method"]
    assert "sum of the two directed mean" in conv["cd"]
    assert conv["contact"]["no_contact_policy"].startswith("skip")


def test_root_alignment_without_pelvis_uses_the_surface_centroid():
    human, box = scene()
    gt = gt_from(human, box)
    fine = human.subdivide()  # another topology, same surface up to tessellation
    r = score_sample(Shape(fine.vertices + 0.3, fine.faces), Shape(box.vertices + 0.3, box.faces), gt, n=2000)
    assert "centroid" in r["conventions"]["alignment"]["method"]
    assert r["cd_object_cm"] == pytest.approx(0.0, abs=0.5)
    assert "nearest vertex" in r["conventions"]["contact"]["topology_transfer"]
    assert r["contact_f1"] > 0.8


def test_procrustes_alignment_same_and_different_topology():
    human, box = scene()
    gt = gt_from(human, box)
    ang = np.radians(20)
    R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    T = Similarity(0.8, R, np.array([0.5, 0.1, -1.0]))
    ph, po = Shape(T.apply(human.vertices), human.faces), Shape(T.apply(box.vertices), box.faces)
    r = score_sample(ph, po, gt, align_mode="procrustes", n=2000)
    assert "correspondences" in r["conventions"]["alignment"]["method"]
    assert r["cd_human_cm"] == pytest.approx(0.0, abs=1e-6) and r["cd_object_cm"] == pytest.approx(0.0, abs=1e-6)
    small = Similarity(1.05, np.eye(3), np.array([0.03, 0.0, 0.02]))
    fine = human.subdivide()
    r2 = score_sample(Shape(small.apply(fine.vertices), fine.faces), Shape(small.apply(box.vertices), box.faces), gt,
                      align_mode="procrustes", n=2000)
    assert "ICP" in r2["conventions"]["alignment"]["method"]
    assert r2["conventions"]["alignment"]["transform"]["s"] == pytest.approx(1 / 1.05, abs=0.01)
    # different topologies: samples no longer correspond, so even a perfect fit keeps a sampling floor
    floor = score_sample(Shape(fine.vertices, fine.faces), Shape(box.vertices, box.faces), gt, align_mode="none", n=2000)
    assert r2["cd_human_cm"] < floor["cd_human_cm"] + 0.2
    unaligned = score_sample(Shape(small.apply(fine.vertices), fine.faces), Shape(small.apply(box.vertices), box.faces),
                             gt, align_mode="none", n=2000)
    assert unaligned["cd_human_cm"] > 3 * r2["cd_human_cm"]


def test_no_contact_policies_and_point_cloud_prediction():
    human, box = scene()
    box.apply_translation((0.5, 0, 0))  # far away: no GT contact
    gt = gt_from(human, box)
    ph, po = Shape(human.vertices, human.faces), Shape(box.vertices, box.faces)
    assert score_sample(ph, po, gt, n=1000)["contact_f1"] is None
    assert score_sample(ph, po, gt, n=1000, no_contact="score")["contact_f1"] == 1.0
    pc = score_sample(Shape(np.asarray(human.vertices)), Shape(np.asarray(box.vertices)), gt, n=1000)
    assert pc["contact_f1"] is None and pc["collision"] is None and pc["gt_has_contact"] is False
    assert "Gaussian" in pc["conventions"]["contact"]


# ---- the stage ------------------------------------------------------------------------------
def _write_gaussians(path, means):
    from stages.core.gaussians import Gaussians
    from stages.core.ply import write_ply

    n = len(means)
    write_ply(path, Gaussians(torch.as_tensor(means, dtype=torch.float32), torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
                              torch.full((n, 3), -5.0), torch.zeros(n), torch.full((n, 3), 0.5)))


@pytest.fixture
def ws_with_gt(tmp_path):
    human, box = scene()
    ws = tmp_path / "ws"
    (ws / "mesh").mkdir(parents=True)
    (ws / "optimize").mkdir()
    human.export(ws / "mesh/human_mesh.obj")
    box.export(ws / "mesh/object_mesh.obj")
    (ws / "mesh/mesh_info.json").write_text(json.dumps({"pelvis": [0.0, 0.0, 3.0]}))
    _write_gaussians(ws / "optimize/human.ply", human.vertices)
    _write_gaussians(ws / "optimize/object.ply", box.vertices)
    gt = tmp_path / "gt"
    gt.mkdir()
    human.export(gt / "human_mesh.ply")
    box.export(gt / "object_mesh.obj")
    labels = np.zeros(len(human.vertices), bool)
    labels[np.argmax(human.vertices[:, 0])] = True
    np.save(gt / "human_contact.npy", labels)
    (gt / "meta.json").write_text(json.dumps({"pelvis": [0.0, 0.0, 3.0], "contact": True, "category": "box"}))
    return ws, gt


def _run(ws, **kw):
    from stages.evaluate.stage import STAGE, EvalParams

    out = ws.parent / "out"
    out.mkdir(exist_ok=True)
    STAGE.run(StageContext(ws=ws, out=out, stage="evaluate"), EvalParams(**kw))
    return json.loads((out / "eval.json").read_text())


def test_stage_writes_eval_json_with_conventions(ws_with_gt):
    ws, gt = ws_with_gt
    r = _run(ws, gt=str(gt), samples=2000)
    assert r["cd_human_cm"] == pytest.approx(0.0, abs=1e-4)  # OBJ text precision
    assert r["contact_recall"] == 1.0  # the single GT label is predicted
    assert r["contact_precision"] < 0.1  # ... among many predicted contact vertices
    assert r["meta"]["category"] == "box"
    assert r["conventions"]["contact"]["gt"] == "human_contact.npy labels"
    assert r["conventions"]["predicted_pelvis_from"] == "mesh/mesh_info.json"
    g = _run(ws, gt=str(gt), samples=2000, gaussians=True)
    assert g["prediction"] == "gaussian centres" and g["contact_f1"] is None
    assert g["collision"] == pytest.approx(r["collision"])
    assert g["cd_human_cm"] < 3.0
    # with the canonical object + optimized pose present, the dagger rows test against it (no conversion)
    from stages.object.pose import save_object_pose

    (ws / "object").mkdir()
    trimesh.creation.box(extents=np.ones(3) / np.sqrt(3)).export(ws / "object/mesh.obj")
    save_object_pose(ws / "optimize/object_pose.json", np.eye(3), [2.0, 0.0, 3.0], 0.2 * np.sqrt(3))  # far away
    g2 = _run(ws, gt=str(gt), samples=2000, gaussians=True)
    assert r["collision"] > 0 and g2["collision"] == 0.0


def test_stage_gt_errors_are_one_line_usage_errors(ws_with_gt, tmp_path):
    ws, gt = ws_with_gt
    with pytest.raises(UsageError, match="no ground truth"):
        _run(ws)
    with pytest.raises(UsageError, match="not a folder"):
        _run(ws, gt=str(tmp_path / "nope"))
    np.save(gt / "human_contact.npy", np.zeros(5, bool))
    with pytest.raises(UsageError, match="one bool per vertex"):
        _run(ws, gt=str(gt))
    (gt / "object_mesh.obj").unlink()
    with pytest.raises(UsageError, match="object_mesh"):
        _run(ws, gt=str(gt))
    with pytest.raises(UsageError, match="--align"):
        _run(ws, gt=str(gt), align="bogus")
