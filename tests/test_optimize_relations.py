"""The relation prior's default (auto: on when the caption has relations, parsed on the fly when
caption.json lists none), its logging (info.json, per-relation losses.csv columns, losses.png) and
the coarse-to-fine contact τ schedule."""

from __future__ import annotations

import csv
import json
import shutil

import pytest

from stages.base import StageContext, UsageError

SIZE = 32


@pytest.fixture(scope="module")
def base_ws(tmp_path_factory):
    from stages.optimize.fixture import make_hoi_workspace

    ws = tmp_path_factory.mktemp("hoi_rel") / "ws"
    make_hoi_workspace(ws, size=SIZE, n_human=600, n_object=150)
    return ws


@pytest.fixture
def ws(base_ws, tmp_path):
    dst = tmp_path / "ws"
    shutil.copytree(base_ws, dst)
    return dst


def _run(ws, tmp_path, **kw):
    from stages.optimize.stage import STAGE, OptimizeParams

    out = tmp_path / "out"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    params = OptimizeParams(**{**dict(steps=2, resolution=SIZE, turntable_frames=2, checkpoint_every=0,
                                      sdf_every=2, backend="none", relation="auto"), **kw})
    res = STAGE.run(StageContext(ws=ws, out=out, stage="optimize"), params)
    with open(out / "optimize/losses.csv") as fh:
        rows = list(csv.DictReader(fh))
    return res, rows


def _caption(ws, **changes):
    cap = json.loads((ws / "caption.json").read_text())
    cap.update(changes)
    (ws / "caption.json").write_text(json.dumps(cap))
    return cap


def test_relation_default_is_auto_and_parses_relations_on_the_fly(ws, tmp_path):
    from stages.optimize.stage import OptimizeParams

    assert OptimizeParams().relation == "auto"
    cap = json.loads((ws / "caption.json").read_text())
    assert "relations" not in cap and "holding" in cap["holistic"] and cap["contact"]
    res, rows = _run(ws, tmp_path, relation="auto")  # contact parts given: holding is L_contact's
    assert res.info["relations"] == [] and res.info["relations_left_to_contact"] == ["holding"]
    _caption(ws, contact=[])  # no contact parts: the prior applies it
    res, rows = _run(ws, tmp_path, relation="auto")
    applied = [r["relation"] for r in res.info["relations"]]
    assert applied == ["holding"]
    assert "rel_holding" in rows[0] and "relation" in rows[0]
    # the logged total relation term is the weighted sum of the per-relation columns
    for row in rows:
        expected = float(row["rel_holding"]) + OptimizeParams().relation_depth_prior * float(row["rel_depth_prior"])
        assert float(row["relation"]) == pytest.approx(expected, rel=1e-4, abs=1e-9)
    info = json.loads((tmp_path / "out/optimize/info.json").read_text())
    assert [r["relation"] for r in info["relations"]] == ["holding"]


def test_an_object_init_object_put_on_the_floor_gets_no_depth_only_relation(ws, tmp_path):
    """depth_source "floor": the depth-only L_relation would move the object off the floor plane, so it is off
    (logged); a floor *clamp* of another cue, no depth source and --relation-dof full keep the relation."""
    from stages.object.pose import load_object_pose, save_object_pose
    from stages.optimize.stage import floor_locked_relations

    cap = json.loads((ws / "caption.json").read_text())
    _caption(ws, contact=[], holistic=f"A person is looking at a {cap['object']} on the floor.")
    R, t, s = load_object_pose(ws / "object/pose.json")
    save_object_pose(ws / "object/pose.json", R, t, s, depth_source="floor")
    res, rows = _run(ws, tmp_path, relation="auto")
    assert res.info["relations"] == [] and res.info["relations_off_on_floor"] == ["looking at"]
    assert res.info["relation_weight"] == 0.0 and "rel_looking_at" not in rows[0]
    res, _ = _run(ws, tmp_path, relation="auto", relation_dof="full")
    assert [r["relation"] for r in res.info["relations"]] == ["looking at"] and res.info["relations_off_on_floor"] == []
    rels = [{"relation": "looking at", "subject": ["head"]}]
    assert floor_locked_relations(rels, "depth", "size prior + floor") == (rels, [])
    assert floor_locked_relations(rels, "depth", None) == (rels, [])
    assert floor_locked_relations(rels, "depth", "floor") == ([], rels)


def test_relation_prior_moves_a_far_object_toward_the_hand(ws, tmp_path):
    """Object 40 cm off sideways: with the prior on (--relation-dof full) the holding term is > 0 and shrinks."""
    from stages.object.pose import load_object_pose, save_object_pose

    _caption(ws, contact=[])
    R, t, s = load_object_pose(ws / "object/pose.json")
    t = t.copy()
    t[0] -= 0.4
    save_object_pose(ws / "object/pose.json", R, t, s, source="test")
    _, rows = _run(ws, tmp_path, steps=4, w_rgb=0, w_mask=0, w_contact=0, w_collision=0, lr_gaussians=0,
                   lr_human_pose=0, relation_dof="full")
    first, last = float(rows[0]["rel_holding"]), float(rows[-1]["rel_holding"])
    assert first > 0 and last < first


def test_depth_only_relation_prior_pulls_the_object_back_along_its_ray(ws, tmp_path):
    """Object pushed 30% farther along its viewing rays (same image): --relation-dof depth (default)
    brings it back toward the hand through log_depth alone."""
    from stages.object.pose import load_object_pose, save_object_pose

    _caption(ws, contact=[])
    R, t, s = load_object_pose(ws / "object/pose.json")
    save_object_pose(ws / "object/pose.json", R, 1.3 * t, 1.3 * s, source="test")
    res, rows = _run(ws, tmp_path, steps=6, w_contact=0, w_collision=0, lr_gaussians=0, lr_human_pose=0)
    first, last = float(rows[0]["rel_holding"]), float(rows[-1]["rel_holding"])
    assert res.info["relation_dof"] == "depth" and first > 0 and last < first
    R2, t2, s2 = load_object_pose(tmp_path / "out/optimize/object_pose.json")
    assert (t2 @ t) / (t @ t) < 1.3 and s2 < 1.3 * s  # moved back toward the camera, scale along with it


def test_relation_off_and_captions_without_relations(ws, tmp_path):
    res, rows = _run(ws, tmp_path, relation="off")
    assert res.info["relations"] == [] and all(float(r["relation"]) == 0 for r in rows)
    assert not any(k.startswith("rel_") for k in rows[0])
    _caption(ws, relations=[])  # the caption stage found none: nothing is parsed again
    res, rows = _run(ws, tmp_path)
    assert res.info["relations"] == [] and all(float(r["relation"]) == 0 for r in rows)


def test_description_only_caption_is_parsed(ws, tmp_path):
    cap = json.loads((ws / "caption.json").read_text())
    cap["description"] = cap.pop("holistic")
    cap["contact"] = []
    (ws / "caption.json").write_text(json.dumps(cap))
    res, _ = _run(ws, tmp_path)
    assert [r["relation"] for r in res.info["relations"]] == ["holding"]


def test_bad_relation_and_tau_options_are_usage_errors(ws, tmp_path):
    with pytest.raises(UsageError, match="--relation"):
        _run(ws, tmp_path, relation="maybe")
    with pytest.raises(UsageError, match="tau"):
        _run(ws, tmp_path, tau_start=-1.0)


def test_contact_tau_schedule():
    from stages.optimize.loop import OptimConfig

    paper = OptimConfig(steps=100, tau=0.1, tau_start=None)
    assert {paper.contact_tau(i) for i in range(100)} == {0.1}
    c = OptimConfig(steps=101, tau=0.1, tau_start=0.4, tau_anneal=0.5)
    taus = [c.contact_tau(i) for i in range(101)]
    assert taus[0] == pytest.approx(0.4) and taus[50] == pytest.approx(0.1) and taus[-1] == pytest.approx(0.1)
    assert taus[25] == pytest.approx(0.2)  # geometric: half-way in the anneal is the geometric mean
    assert all(a >= b for a, b in zip(taus[:-1], taus[1:], strict=True))
    assert OptimConfig(steps=10, tau=0.1, tau_start=0.05).contact_tau(0) == pytest.approx(0.1)


def test_contact_dependent_relation_weight_and_object_lr():
    from stages.optimize.stage import PAPER_LRS, OptimizeParams, effective_lrs, relation_weight

    p = OptimizeParams()
    rels = [{"relation": "next to"}]
    assert relation_weight(p, rels, contact=False) == p.w_relation
    assert relation_weight(p, rels, contact=True) == p.w_relation_contact
    assert relation_weight(p, [], contact=False) == 0.0
    assert effective_lrs(p, contact=True)["lr_object_pose"] == p.lr_object_pose
    assert effective_lrs(p, contact=False)["lr_object_pose"] == p.lr_object_pose  # default: no special rate
    assert effective_lrs(OptimizeParams(lr_object_pose_noncontact=5e-2), contact=False)["lr_object_pose"] == 5e-2
    assert effective_lrs(OptimizeParams(lr_object_pose_noncontact=5e-2), contact=True)["lr_object_pose"] == p.lr_object_pose
    assert effective_lrs(OptimizeParams(paper_lrs=True), contact=False) == PAPER_LRS


def test_noncontact_caption_uses_its_weight_and_lr(ws, tmp_path):
    _caption(ws, contact=[], holistic="A person standing next to a wooden block.")
    res, rows = _run(ws, tmp_path, lr_object_pose_noncontact=5e-2)
    assert [r["relation"] for r in res.info["relations"]] == ["next to"]
    assert res.info["relation_weight"] == 1.0 and res.info["learning_rates"]["lr_object_pose"] == 5e-2
    assert float(rows[0]["lr_object_pose"]) == pytest.approx(5e-2)
