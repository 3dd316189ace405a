"""The chain optimize -> to-mesh -> evaluate on the optimizer's synthetic workspace (slow: ~2-3 min on CPU)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh


@pytest.mark.slow
def test_optimize_to_mesh_evaluate_chain(tmp_path):
    from stages.evaluate.stage import STAGE as EVALUATE
    from stages.evaluate.stage import EvalParams
    from stages.mesh.stage import STAGE as TO_MESH
    from stages.mesh.stage import MeshParams
    from stages.optimize.fixture import make_hoi_workspace
    from stages.optimize.stage import STAGE as OPTIMIZE
    from tehor_cli.pipeline import with_overrides
    from tehor_cli.runner import run_stage

    ws = tmp_path / "ws"
    truth = make_hoi_workspace(ws)
    run_stage(OPTIMIZE, ws, with_overrides(OPTIMIZE.params(), steps=2))
    run_stage(TO_MESH, ws, MeshParams())
    info = json.loads((ws / "mesh/mesh_info.json").read_text())
    assert info["contact_source"] == "gaussians" and info["shift"]["object_handles"] > 0
    gt = ws / "gt"
    gt.mkdir()
    trimesh.Trimesh(truth.human_vertices, truth.human_faces, process=False).export(gt / "human_mesh.ply")
    v = truth.s * np.asarray(truth.mesh.vertices) @ truth.R.T + truth.t
    trimesh.Trimesh(v, truth.mesh.faces, process=False).export(gt / "object_mesh.ply")
    run_stage(EVALUATE, ws, EvalParams(samples=5000))
    e = json.loads((ws / "eval.json").read_text())
    assert e["cd_human_cm"] < 3.0  # two steps barely move the body
    assert e["gt_has_contact"] and e["contact_recall"] is not None
    assert e["collision"] < 0.02
    run_stage(EVALUATE, ws, EvalParams(samples=5000, gaussians=True), force=True)
    g = json.loads((ws / "eval.json").read_text())
    assert g["prediction"] == "gaussian centres" and g["contact_f1"] is None
