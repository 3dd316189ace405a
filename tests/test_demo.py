"""`tehor demo`: CLI validation, and the smallest scenario end to end at low resolution."""

from __future__ import annotations

import importlib
import json

import pytest
from typer.testing import CliRunner


def _app():
    from tehor_cli.app import app

    return app


def test_demo_lists_scenarios():
    r = CliRunner().invoke(_app(), ["demo", "--list"])
    assert r.exit_code == 0, r.output
    for name in ("hold-right-hand", "sit-on", "stand-next-to"):
        assert name in r.output


@pytest.mark.parametrize("args, needle", [(["--scenario", "juggling"], "unknown"), (["--size", "8"], "--size"),
                                          (["--steps", "0"], "--steps")])
def test_demo_rejects_bad_options(args, needle, tmp_path):
    r = CliRunner().invoke(_app(), ["demo", "--out", str(tmp_path / "d"), *args])
    assert r.exit_code == 2, r.output
    assert needle in r.output and "Traceback" not in r.output


def _missing_stages() -> list[str]:
    from stages.registry import PIPELINE

    missing = []
    for name, target in PIPELINE.items():
        try:
            importlib.import_module(target.split(":")[0])
        except ImportError:
            missing.append(name)
    return missing


def test_demo_end_to_end_small(tmp_path, bench_module):
    """The cheapest contact scene at 128², few optimize steps: every stage runs and both columns are filled."""
    missing = _missing_stages()
    if missing:
        pytest.skip(f"stages not in this checkout yet: {', '.join(missing)}")
    from tehor_cli.commands.demo import demo_scene

    run = demo_scene("hold-right-hand", tmp_path / "demo", seed=0, size=128, quick=True)
    assert set(run.seconds) >= {"caption", "init-human", "init-object", "inpaint-bg", "optimize", "to-mesh", "evaluate"}
    for col in (run.before, run.after):
        assert col is not None
        assert col["cd_human_cm"] >= 0 and col["cd_object_cm"] >= 0 and 0 <= col["collision_pct"] <= 100
        assert col["contact_f1"] is not None
    saved = json.loads((run.ws / "demo_metrics.json").read_text())
    assert saved["before"]["cd_object_cm"] == pytest.approx(run.before["cd_object_cm"])
    # the demo's "after" column and the evaluate stage agree (same metrics, same root alignment)
    ev = run.eval_json
    assert ev is not None
    for key in ("cd_human_cm", "cd_object_cm", "contact_f1"):
        assert run.after[key] == pytest.approx(ev[key], rel=1e-6, abs=1e-9), key
    assert run.after["collision_pct"] == pytest.approx(ev["collision_percent"], abs=1e-6)
    # bench/hoi.py's other optimize seeds: a copy that shares the init, its own optimize seed and final state
    seed_workspace = bench_module("hoi").seed_workspace
    ws1, secs, skipped = seed_workspace(run.ws.parent, 1)
    assert ws1 == run.ws.parent / "ws-seed1" and set(secs) == {"optimize", "to-mesh"} and skipped == []
    for f in ("human/body.npz", "object/pose.json", "background.png"):
        assert (ws1 / f).read_bytes() == (run.ws / f).read_bytes(), f
    m0, m1 = (json.loads((w / "manifest.json").read_text())["stages"] for w in (run.ws, ws1))
    assert m0["optimize"]["params"]["seed"] == 0 and m1["optimize"]["params"]["seed"] == 1
    assert {k: v for k, v in m1["optimize"]["params"].items() if k != "seed"} == \
        {k: v for k, v in m0["optimize"]["params"].items() if k != "seed"}  # the pipeline's other settings
    assert (ws1 / "mesh" / "object_mesh.obj").is_file()
    mtime = (ws1 / "optimize" / "object_pose.json").stat().st_mtime_ns
    _, secs_again, skipped = seed_workspace(run.ws.parent, 1)  # nothing changed: the runner skips both stages
    assert (ws1 / "optimize" / "object_pose.json").stat().st_mtime_ns == mtime
    assert skipped == ["optimize", "to-mesh"]
    recorded = json.loads((ws1 / "manifest.json").read_text())["stages"]
    assert secs_again == {k: pytest.approx(recorded[k]["seconds"]) for k in ("optimize", "to-mesh")}  # as they ran
    assert secs_again["optimize"] > 0
    # the same demo again: every stage is up to date; its times are the ones recorded when the stages ran
    again = demo_scene("hold-right-hand", tmp_path / "demo", seed=0, size=128, quick=True)
    assert {"init-human", "init-object", "optimize", "to-mesh"} <= set(again.skipped)
    recorded = json.loads((run.ws / "manifest.json").read_text())["stages"]
    assert again.seconds["optimize"] == pytest.approx(recorded["optimize"]["seconds"]) and again.seconds["optimize"] > 0
    assert again.after["cd_object_cm"] == pytest.approx(run.after["cd_object_cm"])
    from tehor_cli.commands.demo import print_table
    from tehor_cli.console import out

    with out.capture() as cap:
        print_table(again, "again")
    assert "up to date, skipped" in cap.get()  # the caption under the time table; the skipped columns are starred
    # --gt-body: init-human imports the scene's true body (CD_human 0 before optimize), the rest reruns
    gt = demo_scene("hold-right-hand", tmp_path / "demo", seed=0, size=128, quick=True, gt_body=True)
    assert gt.before["cd_human_cm"] == pytest.approx(0.0, abs=1e-3)
    assert run.before["cd_human_cm"] > 0.5
    assert gt.after is not None and gt.after["contact_f1"] is not None
    seed_workspace(run.ws.parent, 1)  # the init changed: the copy is made again from it
    assert (ws1 / "human" / "body.npz").read_bytes() == (gt.ws / "human" / "body.npz").read_bytes()


def test_demo_regenerates_a_scene_written_by_another_generator(tmp_path, monkeypatch):
    """The scene is reused only when scenario, seed, size and the generator's version all match."""
    import tehor_cli.commands.demo as demo
    from stages.synth import scene as synth

    calls = []

    class Stop(Exception):
        pass

    def fake_run(scene_dir, ws, **kw):
        raise Stop

    real = synth.generate_scene
    monkeypatch.setattr(synth, "generate_scene", lambda *a, **k: calls.append(a) or real(*a, **k))
    monkeypatch.setattr(demo, "run_pipeline_on_scene", fake_run)
    for _ in range(2):
        with pytest.raises(Stop):
            demo.demo_scene("hold-right-hand", tmp_path / "d", seed=0, size=64)
    assert len(calls) == 1  # the second call reused it
    stamp = tmp_path / "d" / "scene" / "gt" / "scene.json"
    info = json.loads(stamp.read_text())
    assert info["generator_version"] == synth.GENERATOR_VERSION
    stamp.write_text(json.dumps({**info, "generator_version": synth.GENERATOR_VERSION - 1}))
    with pytest.raises(Stop):
        demo.demo_scene("hold-right-hand", tmp_path / "d", seed=0, size=64)
    assert len(calls) == 2
