"""`tehor evaluate` through the CLI: one workspace, errors with exit codes, --summary tables and CSV."""

from __future__ import annotations

import csv
import json

import numpy as np
import trimesh
from typer.testing import CliRunner

from tehor_cli.app import app


def make_ws(root, name, offset=0.0, contact=True):
    from PIL import Image

    ws = root / name
    (ws / "mesh").mkdir(parents=True)
    Image.new("RGB", (8, 8)).save(ws / "input.png")
    human = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    box.apply_translation((0.38 if contact else 1.0, 0.0, 0.0))
    human.export(ws / "mesh/human_mesh.obj")
    moved = box.copy()
    moved.apply_translation((offset, 0.0, 0.0))
    moved.export(ws / "mesh/object_mesh.obj")
    gt = root / f"gt_{name}"
    gt.mkdir()
    human.export(gt / "human_mesh.obj")
    box.export(gt / "object_mesh.obj")
    (gt / "meta.json").write_text(json.dumps({"category": "box" if contact else "ball"}))
    return ws, gt


def test_evaluate_cli_writes_eval_json_and_caches(tmp_path):
    ws, gt = make_ws(tmp_path, "a", offset=0.05)
    r = CliRunner().invoke(app, ["evaluate", str(ws), "--gt", str(gt), "--samples", "1000"])
    assert r.exit_code == 0, r.output
    data = json.loads((ws / "eval.json").read_text())
    assert data["cd_object_cm"] > 2.0 and data["cd_human_cm"] < 1e-3
    assert "cd_human_cm=" in r.output
    again = CliRunner().invoke(app, ["evaluate", str(ws), "--gt", str(gt), "--samples", "1000"])
    assert again.exit_code == 0 and "up to date" in again.output
    (gt / "object_mesh.obj").write_text((gt / "object_mesh.obj").read_text().replace("v 0.48", "v 0.58", 1))
    changed = CliRunner().invoke(app, ["evaluate", str(ws), "--gt", str(gt), "--samples", "1000"])
    assert changed.exit_code == 0 and "up to date" not in changed.output  # GT files are hashed inputs


def test_evaluate_cli_errors(tmp_path):
    ws, gt = make_ws(tmp_path, "a")
    r = CliRunner().invoke(app, ["evaluate", str(ws), "--gt", str(tmp_path / "missing")])
    assert r.exit_code == 2 and "not a folder" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(app, ["evaluate", str(ws), "--gt", str(gt), "--align", "icp"])
    assert r.exit_code == 2 and "--align" in r.output
    r = CliRunner().invoke(app, ["evaluate", str(ws), str(ws)])
    assert r.exit_code == 2 and "--summary" in r.output


def test_evaluate_summary_groups_and_lists_failures(tmp_path):
    runner = CliRunner()
    wss = []
    for name, off, contact in (("a", 0.0, True), ("b", 0.1, True), ("c", 0.0, False)):
        ws, gt = make_ws(tmp_path, name, off, contact)
        assert runner.invoke(app, ["evaluate", str(ws), "--gt", str(gt), "--samples", "500"]).exit_code == 0
        wss.append(ws)
    broken = tmp_path / "broken"
    broken.mkdir()
    out_csv = tmp_path / "table.csv"
    r = runner.invoke(app, ["evaluate", "--summary", *map(str, wss), str(broken), "--by", "contact",
                            "--csv", str(out_csv)])
    assert r.exit_code == 0, r.output
    assert "broken" in r.output and "no eval.json" in r.output
    rows = list(csv.DictReader(open(out_csv)))
    cd = {row["group"]: row for row in rows if row["metric"] == "cd_object_cm"}
    assert set(cd) == {"contact", "non-contact"}
    assert cd["contact"]["count"] == "2" and cd["non-contact"]["count"] == "1"
    a = json.loads((wss[0] / "eval.json").read_text())["cd_object_cm"]
    b = json.loads((wss[1] / "eval.json").read_text())["cd_object_cm"]
    assert float(cd["contact"]["mean"]) == np.float64(f"{(a + b) / 2:.6g}")
    f1 = {row["group"]: row for row in rows if row["metric"] == "contact_f1"}
    assert f1["non-contact"]["count"] == "0" and f1["non-contact"]["n_null"] == "1"  # skip policy, counted
    assert any(row["metric"] == "FAILED" for row in rows)
    r2 = runner.invoke(app, ["evaluate", "--summary", *map(str, wss), "--by", "meta.category"])
    assert "ball" in r2.output and "box" in r2.output
