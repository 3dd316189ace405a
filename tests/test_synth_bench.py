"""bench/hoi.py's scene list, summary and checks; the comparison picture."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh


@pytest.fixture(scope="module")
def hoi(bench_module):
    return bench_module("hoi")


def test_scene_list_covers_every_scenario(hoi):
    from stages.synth.recipes import CONTACT, NON_CONTACT, SCENARIOS

    scenes = hoi.scene_list(12)
    assert len(scenes) == 12 and len(set(scenes)) == 12
    assert {s for s, _ in scenes} == set(SCENARIOS)
    assert sum(s in CONTACT for s, _ in scenes) >= 5 and sum(s in NON_CONTACT for s, _ in scenes) >= 5
    assert len(set(hoi.scene_list(40))) == 40
    held_out = hoi.scene_list(12, first_seed=2)
    assert [s for s, _ in held_out] == [s for s, _ in scenes]  # the same recipes
    assert {seed for _, seed in held_out} == {2, 3} and not set(held_out) & set(scenes)
    assert hoi.run_name("fit", 0) == "" and hoi.run_name("gt", 0) == "_gt_body"
    assert hoi.run_name("fit", 2) == "_from_seed2" and hoi.run_name("gt", 2) == "_gt_body_from_seed2"


def _row(group, before, after):
    keys = ("cd_human_cm", "cd_object_cm", "contact_f1", "collision_pct")
    return {"group": group, "scenario": "x", "seed": 0, "seconds": {"optimize": 1.0},
            "before": dict(zip(keys, before, strict=True)), "after": dict(zip(keys, after, strict=True))}


def test_summary_and_checks(hoi):
    rows = [
        _row("contact", (6, 40, 0.2, 3.0), (5, 20, 0.6, 0.5)),
        _row("contact", (6, 60, 0.3, 1.0), (5, 10, 0.8, 0.0)),
        _row("non-contact", (6, 30, None, 0.0), (5, 35, None, 0.0)),
        {"group": "contact", "scenario": "y", "seed": 1, "error": "StageFailed: x"},  # failed rows are left out
    ]
    s = hoi.summarize(rows)
    assert s["contact"]["n"] == 2 and s["non-contact"]["n"] == 1
    assert s["contact"]["before"]["cd_object_cm"] == pytest.approx(50)
    assert s["contact"]["after"]["contact_f1"] == pytest.approx(0.7)
    assert s["non-contact"]["after"]["contact_f1"] is None
    res = {d: ok for d, ok, _ in hoi.checks(s)}
    assert res["contact: CD_object after <= 0.6 x before"] is True  # 15 <= 30
    assert res["contact: Contact F1 after >= before + 0.15"] is True
    assert res["contact: collision after <= 1 %"] is True
    assert res["non-contact: CD_object after <= before"] is False  # 35 > 30
    md = hoi.markdown(s, rows, hoi.checks(s), {"n_scenes": 4, "size": 64, "steps": 5, "date": "d", "total_s": 6,
                                               "machine": "m"})
    assert "Before optim." in md and "After optim." in md and "FAIL: non-contact" in md


def test_gt_body_run_imports_each_scenes_body_and_says_so(hoi, tmp_path):
    extra = {"init-human": {"starts": 1}}
    assert hoi.scene_extra(extra, tmp_path, "fit") is extra
    gt = hoi.scene_extra(extra, tmp_path / "scene", "gt")
    assert gt["init-human"] == {"starts": 1, "backend": "import", "body_params": tmp_path / "scene" / "gt" / "body.npz"}
    assert extra == {"init-human": {"starts": 1}}  # the shared overrides are not changed
    s = hoi.summarize([_row("contact", (6, 40, 0.2, 3.0), (5, 20, 0.6, 0.5))])
    meta = {"n_scenes": 1, "size": 64, "steps": 5, "date": "d", "total_s": 6, "machine": "m"}
    md = hoi.markdown(s, [], hoi.checks(s), {**meta, "body": "gt"})
    assert "ground-truth body" in md and "hoi_example.png" not in md
    assert "hoi_example.png" in hoi.markdown(s, [], hoi.checks(s), meta)
    held = hoi.markdown(s, [], hoi.checks(s), {**meta, "first_seed": 2})
    assert "held-out scenes (seeds from 2)" in held and "hoi_example.png" not in held


def test_checks_without_data(hoi):
    s = hoi.summarize([])
    assert all(ok is None for _, ok, _ in hoi.checks(s))


def test_comparison_strip_shows_the_difference():
    from stages.core.camera import Camera
    from stages.synth.pictures import comparison_strip

    cam = Camera.from_fov(64, 64, 50)
    human = trimesh.creation.capsule(height=1.0, radius=0.2)
    human.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    human.apply_translation([0, 0, 3.0])
    obj = trimesh.creation.box(extents=[0.3, 0.3, 0.3])
    obj.apply_translation([0.4, 0, 3.0])
    moved = obj.copy()
    moved.apply_translation([-0.8, 0, 0])
    img = np.zeros((64, 64, 3), dtype=np.float32)
    strip = comparison_strip(img, cam, (human, moved), (human, obj))
    assert strip.shape == (64, 256, 3)
    before, after = strip[:, 64:128], strip[:, 128:192]
    assert (np.abs(before - after).max(axis=2) > 0.1).sum() > 40  # the object moved (two ~7x7 px boxes)
    orange = (after[..., 0] > 0.6) & (after[..., 2] < 0.4)
    assert orange[:, 32:].sum() > orange[:, :32].sum()  # the final object is right of centre


@pytest.fixture(scope="module")
def relation_bench(bench_module):
    return bench_module("relation_prior")


def test_relation_bench_summary_and_table(relation_bench):
    def row(scene, group, f, off, init, on):
        m = lambda cd: cd and {"metrics": {"cd_object_cm": cd}, "relations": ["looking at"], "left_to_contact": []}  # noqa: E731
        return {"scene": scene, "group": group, "factor": f, "off": m(off), "init": m(init), "auto": m(on)}

    rows = [row("a", "non-contact", 1.0, 10.0, 9.0, 8.0), row("b", "non-contact", 1.0, 6.0, 7.0, 6.0),
            row("a", "non-contact", 0.75, 90.0, 60.0, 30.0), row("c", "contact", 1.0, 5.0, None, 5.0)]
    summary = relation_bench.summarize(rows)
    by = {(s["group"], s["factor"]): s for s in summary}
    assert by[("non-contact", 1.0)]["off"] == 8.0 and by[("non-contact", 1.0)]["auto"] == 7.0
    assert by[("non-contact", 1.0)]["ratio"] == pytest.approx(7.0 / 8.0)
    assert by[("non-contact", 1.0)]["ratio_loss"] == pytest.approx(7.0 / 8.0)
    assert by[("non-contact", 0.75)]["ratio"] == pytest.approx(1 / 3)
    assert by[("non-contact", 0.75)]["ratio_loss"] == pytest.approx(0.5)
    assert by[("contact", 1.0)]["n"] == 1 and by[("contact", 1.0)]["init"] is None
    assert by[("contact", 1.0)]["ratio_loss"] is None
    md = relation_bench.markdown(summary, rows, {"scenes": 3, "size": 64, "steps": 2, "date": "d", "total_s": 60.0,
                                                 "machine": "m"})
    assert "| non-contact | 0.75 | 1 | 90.00 | 60.00 | 30.00 | 0.33 | 0.50 |" in md and "looking at" in md
    assert "| contact | 1 | 1 | 5.00 | — | 5.00 | 1.00 | — |" in md


def test_relation_bench_scales_the_object_depth_about_the_camera(relation_bench, tmp_path):
    from stages.object.pose import load_object_pose, save_object_pose

    ws = tmp_path / "ws"
    (ws / "object").mkdir(parents=True)
    R = np.eye(3)
    save_object_pose(ws / "object" / "pose.json", R, np.array([0.1, -0.2, 2.0]), 0.3)
    relation_bench.scale_object_depth(ws, 1.3)
    R2, t2, s2 = load_object_pose(ws / "object" / "pose.json")
    np.testing.assert_allclose(R2, R)
    np.testing.assert_allclose(t2, [0.13, -0.26, 2.6])
    assert s2 == pytest.approx(0.39)


def test_best_depth_diagnostic_and_the_f1_threshold_shown(hoi):
    rows = [_row("contact", (6, 40, 0.2, 3.0), (5, 20, 0.6, 0.5)), _row("contact", (6, 60, 0.3, 1.0), (5, 10, 0.8, 0.0))]
    rows[0]["after_best_depth"] = {"cd_object_cm": 12.0, "k": 0.95}
    rows[1]["after_best_depth"] = {"cd_object_cm": 8.0, "k": 1.02}
    s = hoi.summarize(rows)
    assert s["contact"]["after_best_depth"]["cd_object_cm"] == pytest.approx(10.0)
    assert s["non-contact"]["after_best_depth"]["cd_object_cm"] is None
    vals = {d: v for d, _, v in hoi.checks(s)}
    assert vals["contact: Contact F1 after >= before + 0.15"] == "0.7000 vs 0.4000"  # the threshold, not "before"
    md = hoi.markdown(s, rows, hoi.checks(s), {"n_scenes": 2, "size": 64, "steps": 5, "date": "d", "total_s": 6,
                                               "machine": "m"})
    assert "contact 15.000 → 10.000 cm (0.200 × before)" in md
    assert "| 12.000 (0.950) | — |" in md and "| 8.000 (1.020) | — |" in md
    assert "body distance" not in hoi.body_distance_paragraph(rows)  # no ratios recorded: no paragraph
    rows[0]["body_distance_ratio"] = {"before": 1.06, "after": 1.061}
    rows[1]["body_distance_ratio"] = {"before": 0.97, "after": 0.97}
    md = hoi.markdown(s, rows, hoi.checks(s), {"n_scenes": 2, "size": 64, "steps": 5, "date": "d", "total_s": 6,
                                               "machine": "m"})
    assert "| 12.000 (0.950) | 1.060 |" in md and "0.970–1.060, median |k − 1| 4.5 %" in md
    assert "up to date" not in md
    rows[0]["skipped"] = ["optimize"]
    assert "1 of 2 stage runs were up to date and skipped" in hoi.skipped_note(rows)
    md_gt = hoi.markdown(s, rows, hoi.checks(s), {"n_scenes": 2, "size": 64, "steps": 5, "date": "d", "total_s": 6,
                                                  "machine": "m", "body": "gt"})
    assert "median |k − 1|" not in md_gt
    assert "best depth" not in hoi.best_depth_paragraph(hoi.summarize([_row("contact", (6, 40, 0.2, 3.0), (5, 20, 0.6, 0.5))]))


def test_several_optimize_seeds_are_averaged_and_shown_per_seed(hoi):
    a = hoi.mean_metrics([{"cd_object_cm": 4.0, "contact_f1": None, "alignment": "root"},
                          {"cd_object_cm": 6.0, "contact_f1": 0.5, "alignment": "root"}])
    assert a == {"cd_object_cm": 5.0, "contact_f1": 0.5, "alignment": "root"}
    rows = [_row("contact", (6, 40, 0.2, 3.0), (5, 20, 0.6, 0.5)), _row("contact", (6, 60, 0.3, 1.0), (5, 10, 0.8, 0.0)),
            _row("non-contact", (6, 30, None, 0.0), (5, 35, None, 0.0))]
    for r, by in zip(rows, ([20, 24], [10, 12], [35, 35]), strict=True):
        r["after_by_seed"] = {str(k): {**r["after"], "cd_object_cm": v} for k, v in enumerate(by)}
    s = hoi.summarize(rows)
    assert s["contact"]["after_by_seed"]["0"]["cd_object_cm"] == pytest.approx(15.0)
    assert s["contact"]["after_by_seed"]["1"]["cd_object_cm"] == pytest.approx(18.0)
    table = "\n".join(hoi.seed_table(s))
    assert "mean over 2 optimize seeds" in table and "| 1 | 18.000 | 0.700 (+0.4500)" in table
    assert hoi.seed_table(hoi.summarize(rows[:1] + [_row("contact", (6, 60, 0.3, 1.0), (5, 10, 0.8, 0.0))])) == []
    md = hoi.markdown(s, rows, hoi.checks(s), {"n_scenes": 3, "size": 64, "steps": 5, "date": "d", "total_s": 6,
                                               "machine": "m", "optimize_seeds": 2})
    assert "20.000 / 24.000" in md and "optimize seeds per scene: 2" in md
    rows[0]["seconds_other_seeds"] = {"1": {"optimize": 2.0, "to-mesh": 0.5}}
    assert hoi.scene_seconds(rows[0]) == pytest.approx(3.5)
