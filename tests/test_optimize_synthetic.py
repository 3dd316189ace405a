"""The synthetic check of issue 9: known body, known object in contact with the right hand,
object pose perturbed by 15 cm and 20°; recon + contact + collision (the stage's default
weights and learning rates, human parameters optimized too) must cut the object's Chamfer
distance to the truth by >= 50% and end with < 1% of the human vertices inside the object."""

from __future__ import annotations

import pytest

from stages.base import StageContext


def _check(tmp_path, size: int, n_human: int, n_object: int, steps: int, paper_lrs: bool = False,
           renderer: str = "auto"):
    from stages.optimize.fixture import human_inside_fraction, make_hoi_workspace, object_chamfer_m
    from stages.optimize.loop import OptimConfig, Optimization
    from stages.optimize.losses import LossWeights
    from stages.optimize.stage import OptimizeParams, effective_lrs, load_inputs

    ws = tmp_path / "ws"
    truth = make_hoi_workspace(ws, size=size, n_human=n_human, n_object=n_object, perturb_m=0.15, perturb_deg=20.0,
                               render_backend=renderer)
    p = OptimizeParams(paper_lrs=paper_lrs)
    loaded = load_inputs(StageContext(ws=ws, out=tmp_path / "out", stage="optimize"), p, size)
    weights = LossWeights(rgb=p.w_rgb, mask=p.w_mask, appr=0.0, contact=p.w_contact, collision=p.w_collision)
    config = OptimConfig(steps=steps, weights=weights, lr_decay=p.lr_decay, tau=p.tau, sdf_every=p.sdf_every,
                         render_backend=renderer, **effective_lrs(p))
    loop = Optimization(loaded.scene, loaded.targets, config)
    start_cd = object_chamfer_m(truth, truth.R0, truth.t0, truth.s)
    loop.run()
    R, t, s = loop.scene.pose.numpy()
    end_cd = object_chamfer_m(truth, R, t, s)
    verts = loop.scene.forward().body.vertices.detach().double().numpy()
    inside = human_inside_fraction(truth, R, t, s, human_vertices=verts)
    assert start_cd > 0.1  # the perturbation is real: > 10 cm Chamfer
    assert end_cd <= 0.5 * start_cd, (start_cd, end_cd)
    assert inside < 0.01, inside
    return start_cd, end_cd, inside


def test_perturbed_object_pose_is_recovered_small(tmp_path):
    # 100 steps since the human rate went back to the paper's 1e-4 (session 9): at 60 steps the object
    # ends 9.3 cm off (a 46 % cut; 1.8 cm at the old 1e-3), at 100 steps 4.4 cm
    _check(tmp_path, size=64, n_human=2500, n_object=800, steps=100)


@pytest.mark.slow
@pytest.mark.parametrize("paper_lrs", [False, True])
def test_perturbed_object_pose_is_recovered_full(tmp_path, paper_lrs):
    _check(tmp_path, size=128, n_human=10000, n_object=3000, steps=200, paper_lrs=paper_lrs)
