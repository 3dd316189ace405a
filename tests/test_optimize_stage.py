"""`tehor optimize` end to end on a tiny synthetic workspace: outputs, guidance backends on tiny
random-weight models (gradients reach human pose, object pose and colours), resume, Ctrl-C, errors."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from stages.base import StageContext, UsageError

SIZE = 40


@pytest.fixture(scope="module")
def base_ws(tmp_path_factory):
    from stages.optimize.fixture import make_hoi_workspace

    ws = tmp_path_factory.mktemp("hoi_stage") / "ws"
    make_hoi_workspace(ws, size=SIZE, n_human=1200, n_object=300)
    return ws


@pytest.fixture
def ws(base_ws, tmp_path):
    dst = tmp_path / "ws"
    shutil.copytree(base_ws, dst)
    return dst


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    pytest.importorskip("diffusers")
    from stages.core.guidance.tiny import make_tiny_clip, make_tiny_sd

    root = tmp_path_factory.mktemp("hf")
    return {"sds": make_tiny_sd(root / "sd"), "clip": make_tiny_clip(root / "clip")}


def _params(**kw):
    from stages.optimize.stage import OptimizeParams

    base = dict(steps=3, resolution=SIZE, turntable_frames=2, checkpoint_every=0, sdf_every=2)
    base.update(kw)
    return OptimizeParams(**base)


def _run(ws, tmp_path, **kw):
    from stages.optimize.stage import STAGE

    out = tmp_path / "out"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir()
    ctx = StageContext(ws=ws, out=out, stage="optimize")
    return STAGE.run(ctx, _params(**kw)), out


def test_stage_writes_every_output(ws, tmp_path):
    from stages.core.body import load_body_model
    from stages.core.body.params import BodyParams
    from stages.core.ply import read_ply
    from stages.object.pose import load_object_pose
    from stages.optimize.stage import OUTPUTS

    res, out = _run(ws, tmp_path, backend="none")
    assert res.backend == "none" and "without L_appr" in res.info["note"]
    for rel in OUTPUTS:
        assert (out / rel).is_file(), rel
    assert len(list((out / "optimize/renders").glob("novel_*.png"))) == 4
    R, t, s = load_object_pose(out / "optimize/object_pose.json")
    assert s > 0
    assert len(read_ply(out / "optimize/human.ply")) == 1200 and len(read_ply(out / "optimize/object.ply")) == 300
    saved, fit = BodyParams.load(out / "optimize/body.npz"), BodyParams.load(ws / "human/body.npz")
    # the caption's right hand: its arm's bones are their own group, and the saved body has their moved rows
    info = json.loads((out / "optimize/info.json").read_text())
    assert "upperarm01.R" in info["contact_limbs"] and info["learning_rates"]["lr_contact_limbs"] == 3e-3
    body = load_body_model(fit.model)
    limb = [body.bone_names.index(n) for n in info["contact_limbs"]]
    assert not torch.equal(saved.pose[limb], fit.pose[limb])
    rows = (out / "optimize/losses.csv").read_text().splitlines()
    assert len(rows) == 4 and rows[0].startswith("step,rgb,mask,appr,contact,collision")
    assert not (ws / ".tehor-resume/optimize.pt").exists()


@pytest.mark.parametrize("kind", ["sds", "clip"])
def test_guidance_gradients_reach_pose_and_colours(ws, tiny_models, kind):
    from stages.core.guidance import load_guidance
    from stages.optimize.loop import OptimConfig, Optimization
    from stages.optimize.losses import LossWeights
    from stages.optimize.stage import OptimizeParams, load_inputs

    ctx = StageContext(ws=ws, out=ws / "unused", stage="optimize")
    loaded = load_inputs(ctx, OptimizeParams(), SIZE)
    model = {"sd_model" if kind == "sds" else "clip_model": tiny_models[kind]}
    g = load_guidance(kind, loaded.targets.prompt, **model)
    weights = LossWeights(rgb=0, mask=0, appr=1, contact=0, collision=0)
    loop = Optimization(loaded.scene, loaded.targets, OptimConfig(weights=weights, novel_size=32, upper_body_prob=0.0,
                                                                  seed=1), g)
    terms, info = loop.losses(loop.scene.forward(), 0)
    assert terms["appr"].requires_grad and float(terms["appr"].detach()) > 0
    terms["appr"].backward()
    sc = loop.scene
    for name, t in {"body pose": sc.params.pose, "object t": sc.pose.t, "object rot": sc.pose.rot6d,
                    "human rgb": sc.human.rgb, "object rgb": sc.object.rgb}.items():
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0, name


@pytest.mark.parametrize("kind", ["sds", "clip"])
def test_stage_runs_with_guidance_backends(ws, tmp_path, tiny_models, kind):
    model = {"sd_model": str(tiny_models["sds"])} if kind == "sds" else {"clip_model": str(tiny_models["clip"])}
    res, out = _run(ws, tmp_path, backend="auto", steps=2, **model)
    assert res.backend == kind
    hist = (out / "optimize/losses.csv").read_text().splitlines()
    header = hist[0].split(",")
    appr = [float(r.split(",")[header.index("appr")]) for r in hist[1:]]
    assert all(a > 0 for a in appr)


def test_resume_after_interrupt_matches_uninterrupted_run(ws, tmp_path, monkeypatch):
    from stages.optimize import loop as loop_mod

    ref, ref_out = _run(ws, tmp_path, backend="none", steps=4, checkpoint_every=2)
    ref_pose = json.loads((ref_out / "optimize/object_pose.json").read_text())

    real_step = loop_mod.Optimization.step

    def interrupted_step(self):
        if self.step_index == 3:
            raise KeyboardInterrupt
        return real_step(self)

    monkeypatch.setattr(loop_mod.Optimization, "step", interrupted_step)
    with pytest.raises(KeyboardInterrupt):
        _run(ws, tmp_path, backend="none", steps=4, checkpoint_every=2)
    ck = torch.load(ws / ".tehor-resume/optimize.pt", weights_only=False)
    assert ck["step"] == 3
    monkeypatch.setattr(loop_mod.Optimization, "step", real_step)
    res, out = _run(ws, tmp_path, backend="none", steps=4, checkpoint_every=2, resume=True)
    assert res.info["resumed_from"] == 3
    assert json.loads((out / "optimize/object_pose.json").read_text()) == ref_pose
    assert _losses(out) == _losses(ref_out)
    # a resume with different settings is refused in one line
    (ws / ".tehor-resume").mkdir(exist_ok=True)
    shutil.copy(out / "optimize/checkpoint.pt", ws / ".tehor-resume/optimize.pt")
    with pytest.raises(UsageError, match="different settings .*w_mask"):
        _run(ws, tmp_path, backend="none", steps=4, w_mask=2.0, resume=True)


def _losses(out):
    import csv

    with open(out / "optimize/losses.csv") as fh:
        return [{k: v for k, v in row.items() if k != "seconds"} for row in csv.DictReader(fh)]


def test_bad_inputs_give_one_line_errors(ws, tmp_path):
    with pytest.raises(UsageError, match="--steps"):
        _run(ws, tmp_path, steps=0)
    with pytest.raises(UsageError, match="--guidance clip needs --clip-model"):
        _run(ws, tmp_path, backend="clip")
    (ws / "object/pose.json").write_text("{not json")
    with pytest.raises(UsageError, match="pose.json"):
        _run(ws, tmp_path, backend="none")
    (ws / "masks/human.png").unlink()
    with pytest.raises(UsageError, match="masks/human.png"):
        _run(ws, tmp_path, backend="none")


def test_cli_runs_the_stage_and_reports_bad_flags(ws):
    typer_testing = pytest.importorskip("typer.testing")
    from tehor_cli.app import app

    runner = typer_testing.CliRunner()
    bad = runner.invoke(app, ["optimize", str(ws), "--steps", "0"])
    assert bad.exit_code == 2 and "--steps 0" in bad.output
    bad = runner.invoke(app, ["optimize", str(ws), "--relation", "maybe"])
    assert bad.exit_code == 2 and "--relation" in bad.output
    ok = runner.invoke(app, ["optimize", str(ws), "--steps", "2", "--resolution", str(SIZE), "--turntable-frames", "2",
                             "--guidance", "none", "--device", "cpu"])
    assert ok.exit_code == 0, ok.output
    assert (ws / "optimize/object_pose.json").is_file() and (ws / "optimize/turntable.gif").is_file()
    manifest = json.loads((ws / "manifest.json").read_text())
    assert manifest["stages"]["optimize"]["backend"] == "none"
    again = runner.invoke(app, ["optimize", str(ws), "--steps", "2", "--resolution", str(SIZE), "--turntable-frames", "2",
                                "--guidance", "none", "--device", "cpu"])
    assert again.exit_code == 0 and "up to date" in again.output


def test_relation_prior_is_integrated(ws, tmp_path):
    cap = json.loads((ws / "caption.json").read_text())
    cap["relations"] = [{"relation": "holding", "subject": ["right hand"], "confidence": 1.0, "mode": "any"}]
    (ws / "caption.json").write_text(json.dumps(cap))
    from stages.optimize.loop import OptimConfig, Optimization
    from stages.optimize.losses import LossWeights
    from stages.optimize.stage import OptimizeParams, load_inputs, relation_term

    ctx = StageContext(ws=ws, out=ws / "unused", stage="optimize")
    loaded = load_inputs(ctx, OptimizeParams(), SIZE)
    with torch.no_grad():  # move the object 30 cm away from the hand so that "holding" is violated
        loaded.scene.pose.t += torch.tensor([-0.3, 0.0, 0.0])
    weights = LossWeights(rgb=0, mask=0, appr=0, contact=0, collision=0, relation=1.0)
    for dof in ("full", "depth"):
        loop = Optimization(loaded.scene, loaded.targets, OptimConfig(weights=weights),
                            extra_terms={"relation": relation_term(cap["relations"], loaded.canon_bounds, dof)})
        loop.opt.zero_grad(set_to_none=True)
        terms, _ = loop.losses(loop.scene.forward(), 0)
        assert float(terms["relation"].detach()) > 0
        terms["relation"].backward()
        pose, body = loop.scene.pose, loop.scene.params
        if dof == "full":
            assert pose.t.grad.abs().sum() > 0 and body.pose.grad.abs().sum() > 0
        else:  # only the depth along the viewing rays, nothing of the body
            assert pose.log_depth.grad.abs() > 0
            assert pose.t.grad is None and pose.rot6d.grad is None and pose.log_s.grad is None
            assert body.pose.grad is None and body.transl.grad is None
    # log_depth is invisible in the front view: scaling t and s about the camera keeps the silhouette
    fwd0 = loop.scene.forward()
    with torch.no_grad():
        a0 = loop._render_front(fwd0).group_alpha[1]
        loop.scene.pose.log_depth += 0.2
        a1 = loop._render_front(loop.scene.forward()).group_alpha[1]
        loop.scene.pose.log_depth -= 0.2
    assert a0.sum() > 10 and (a0 - a1).abs().max() < 0.05
    res, out = _run(ws, tmp_path, backend="none", steps=2, relation="on")
    assert "relation" in (out / "optimize/losses.csv").read_text().splitlines()[0]


def test_relation_prior_measures_against_the_fitted_body(ws):
    """relation_term(body_out=fit): the relations are measured against the given (init-human) body, so a
    body the image terms have moved meanwhile changes nothing; without it, the current body counts."""
    from stages.optimize.loop import OptimConfig, Optimization
    from stages.optimize.losses import LossWeights
    from stages.optimize.stage import OptimizeParams, load_inputs, relation_term

    rels = [{"relation": "holding", "subject": ["right hand"], "confidence": 1.0, "mode": "any"}]
    loaded = load_inputs(StageContext(ws=ws, out=ws / "unused", stage="optimize"), OptimizeParams(), SIZE)
    with torch.no_grad():
        loaded.scene.pose.t += torch.tensor([-0.3, 0.0, 0.0])  # "holding" violated
        fit = loaded.scene.body.forward(loaded.scene.params)
    weights = LossWeights(rgb=0, mask=0, appr=0, contact=0, collision=0, relation=1.0)
    values = {}
    for name, body_out in (("fit", fit), ("current", None)):
        loop = Optimization(loaded.scene, loaded.targets, OptimConfig(weights=weights),
                            extra_terms={"relation": relation_term(rels, loaded.canon_bounds, "depth", body_out=body_out)})
        before = float(loop.losses(loop.scene.forward(), 0)[0]["relation"].detach())
        with torch.no_grad():  # the image terms bend the right arm meanwhile
            saved = loop.scene.params.pose.clone()
            loop.scene.params.pose += 0.3
        terms, _ = loop.losses(loop.scene.forward(), 0)
        terms["relation"].backward()
        values[name] = (before, float(terms["relation"].detach()))
        assert loop.scene.pose.log_depth.grad.abs() > 0 and loop.scene.params.pose.grad is None
        with torch.no_grad():
            loop.scene.params.pose.copy_(saved)
    assert values["fit"][0] > 0 and values["fit"][1] == pytest.approx(values["fit"][0])
    assert values["current"][0] == pytest.approx(values["fit"][0]) and values["current"][1] != pytest.approx(values["current"][0])


def test_image_terms_leave_the_depth_scale_alone(ws):
    """log_depth is the direction the image cannot see: the front-view terms give it no gradient (Adam
    would turn their filter-level residue into full-size steps along the viewing rays)."""
    from stages.optimize.loop import OptimConfig, Optimization
    from stages.optimize.losses import LossWeights
    from stages.optimize.stage import OptimizeParams, load_inputs

    ctx = StageContext(ws=ws, out=ws / "unused", stage="optimize")
    loaded = load_inputs(ctx, OptimizeParams(), SIZE)
    with torch.no_grad():
        loaded.scene.pose.t += torch.tensor([0.05, 0.0, 0.0])  # something for the image terms to fix
    weights = LossWeights(rgb=1, mask=1, appr=0, contact=0, collision=0, relation=0)
    loop = Optimization(loaded.scene, loaded.targets, OptimConfig(steps=3, weights=weights))
    t0 = loop.scene.pose.t.detach().clone()
    loop.run()
    assert float(loop.scene.pose.log_depth) == 0.0
    assert (loop.scene.pose.t.detach() - t0).abs().max() > 0


def test_contact_relations_are_left_to_the_contact_term():
    from stages.optimize.stage import split_contact_relations

    rels = [{"relation": "holding", "subject": ["right hand"]}, {"relation": "looking at", "subject": ["head"]}]
    kept, by_contact = split_contact_relations(rels, has_contact=True)
    assert [r["relation"] for r in kept] == ["looking at"] and [r["relation"] for r in by_contact] == ["holding"]
    assert split_contact_relations(rels, has_contact=False) == (rels, [])


def test_seat_relations_get_the_object_points(ws):
    """Only sitting on / riding read the object's points; the term passes them (depth-gated) to the seat test."""
    from stages.core.guidance import relations as rel
    from stages.optimize.loop import OptimConfig, Optimization
    from stages.optimize.losses import LossWeights
    from stages.optimize.stage import OptimizeParams, load_inputs, relation_term

    ctx = StageContext(ws=ws, out=ws / "unused", stage="optimize")
    loaded = load_inputs(ctx, OptimizeParams(), SIZE)
    weights = LossWeights(rgb=0, mask=0, appr=0, contact=0, collision=0, relation=1.0)
    sit = [{"relation": "sitting on", "subject": ["hips"], "mode": "all"}]
    loop = Optimization(loaded.scene, loaded.targets, OptimConfig(weights=weights),
                        extra_terms={"relation": relation_term(sit, loaded.canon_bounds, "depth")})
    fwd = loop.scene.forward()
    value, _ = loop.extra_terms["relation"](loop, fwd, 0)
    pelvis = fwd.body.joints[loop.scene.body.joint_index("pelvis")].detach()
    points = loop.scene.object_points(fwd).detach()
    box = rel.object_box(*loaded.canon_bounds, fwd.R.detach(), fwd.t.detach(), fwd.s.detach())
    expected = rel.sitting_on_loss(pelvis, box, torch.tensor([0.0, -1.0, 0.0]), points)
    assert float(value) == pytest.approx(float(expected), rel=1e-5, abs=1e-9) and float(value) > 0
    value.backward()
    assert loop.scene.pose.log_depth.grad.abs() > 0


def test_steps_default_to_80_without_guidance_and_200_with_it():
    """Without L_appr longer runs drift from the init (docs/departures.md, sessions 12 and 15), so --steps
    defaults to 80 for guidance none and to the paper's N = 200 for sds / clip; a given --steps wins."""
    from stages.optimize.stage import OptimizeParams, resolved_steps

    assert resolved_steps(OptimizeParams(), "none") == 80
    assert resolved_steps(OptimizeParams(), "sds") == 200 and resolved_steps(OptimizeParams(), "clip") == 200
    assert resolved_steps(OptimizeParams(steps=7), "none") == 7 and resolved_steps(OptimizeParams(steps=7), "sds") == 7
