"""Units of the optimize stage: 6D rotations, object posing, view sampling, contact loss (fast vs
reference), NaN rollback, checkpoint/resume and seed reproducibility on a tiny synthetic scene."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from stages.core.gaussians import similarity_transform
from stages.core.rotations import matrix_to_quat
from stages.optimize.losses import (
    LossWeights,
    contact_loss,
    contact_loss_reference,
    recon_mask_amodal,
    recon_mask_amodal_reference,
)
from stages.optimize.pose import (
    ObjectPose,
    matrix_to_rotation_6d,
    rotation_6d_to_matrix,
)
from stages.optimize.views import ELEVATION_DEG, SCENE_RADIUS, UPPER_RADIUS, camera_position, sample_view


def _random_rotation(seed: int) -> torch.Tensor:
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64))
    return (q * torch.sign(torch.linalg.det(q))).float()


def test_rotation_6d_round_trip_and_any_vector_is_a_rotation():
    for seed in range(5):
        R = _random_rotation(seed)
        torch.testing.assert_close(rotation_6d_to_matrix(matrix_to_rotation_6d(R)), R, atol=1e-5, rtol=0)
    d6 = torch.randn(50, 6, generator=torch.Generator().manual_seed(9))
    R = rotation_6d_to_matrix(d6)
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3).expand(50, 3, 3), atol=1e-5, rtol=0)
    assert torch.allclose(torch.linalg.det(R), torch.ones(50), atol=1e-5)


def test_matrix_to_quat_matches_rotation_and_gradients_flow():
    from stages.core.rotations import quat_to_matrix

    for seed in range(6):
        R = _random_rotation(seed)
        q = matrix_to_quat(R)
        torch.testing.assert_close(quat_to_matrix(q[None])[0], R, atol=1e-5, rtol=0)
    pose = ObjectPose(_random_rotation(1).numpy(), [0.1, 0.2, 2.0], 0.4).requires_grad_(True)
    from stages.core.gaussians import Gaussians

    g = Gaussians(torch.randn(10, 3), torch.nn.functional.normalize(torch.randn(10, 4), dim=1), torch.zeros(10, 3),
                  torch.zeros(10), torch.rand(10, 3))
    w = similarity_transform(g, pose.R(), pose.t, pose.s())
    torch.testing.assert_close(w.means, 0.4 * g.means @ pose.R().T + pose.t)
    (w.means.sum() + w.quats.sum() + w.log_scales.sum()).backward()
    assert all(torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0 for t in pose.tensors().values())
    R, t, s = pose.numpy()
    assert abs(s - 0.4) < 1e-6 and np.allclose(t, [0.1, 0.2, 2.0], atol=1e-6)


def test_view_sampling_ranges():
    g = torch.Generator().manual_seed(0)
    center, spine = torch.tensor([0.0, 0.0, 3.0]), torch.tensor([0.1, -0.3, 3.0])
    kinds = {"scene": 0, "upper": 0}
    for _ in range(200):
        v = sample_view(center, spine, 64, g)
        kinds[v.kind] += 1
        lo, hi = SCENE_RADIUS if v.kind == "scene" else UPPER_RADIUS
        assert lo <= v.radius <= hi and ELEVATION_DEG[0] <= v.elevation <= ELEVATION_DEG[1]
        assert -180 <= v.azimuth <= 180
        c = center if v.kind == "scene" else spine
        assert abs(float((camera_position(v.viewmat) - c).norm()) - v.radius) < 1e-4
        # the centre projects to the image centre
        pc = v.viewmat[:3, :3] @ c + v.viewmat[:3, 3]
        uv = (v.K @ pc)[:2] / pc[2]
        assert torch.allclose(uv, torch.tensor([32.0, 32.0]), atol=1e-3)
    assert kinds["scene"] > 60 and kinds["upper"] > 60


def test_contact_loss_matches_dense_reference_forward_and_grad():
    gen = torch.Generator().manual_seed(3)
    h = (torch.rand(300, 3, generator=gen) * 0.3).requires_grad_(True)
    o = (torch.rand(500, 3, generator=gen) * 0.3 + 0.1).requires_grad_(True)
    h2, o2 = h.detach().clone().requires_grad_(True), o.detach().clone().requires_grad_(True)
    a, b = contact_loss(h, o, 0.1), contact_loss_reference(h2, o2, 0.1)
    torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)
    a.backward()
    b.backward()
    torch.testing.assert_close(h.grad, h2.grad, atol=1e-6, rtol=1e-4)
    torch.testing.assert_close(o.grad, o2.grad, atol=1e-6, rtol=1e-4)
    # distances over tau do not count
    far = contact_loss(torch.zeros(4, 3), torch.ones(4, 3), 0.1)
    assert float(far) == 0.0


def test_amodal_mask_matches_per_pixel_reference_forward_and_grad():
    gen = torch.Generator().manual_seed(5)
    ah, ao = torch.rand(9, 11, generator=gen).requires_grad_(True), torch.rand(9, 11, generator=gen).requires_grad_(True)
    mh, mo = (torch.rand(9, 11, generator=gen) > 0.5).float(), (torch.rand(9, 11, generator=gen) > 0.6).float()
    mo[mh > 0] = 0.0  # disjoint, as a human and an object mask of one image
    ah2, ao2 = ah.detach().clone().requires_grad_(True), ao.detach().clone().requires_grad_(True)
    a, b = recon_mask_amodal(ah, ao, mh, mo), recon_mask_amodal_reference(ah2, ao2, mh, mo)
    torch.testing.assert_close(a, b)
    a.backward()
    b.backward()
    torch.testing.assert_close(ah.grad, ah2.grad)
    torch.testing.assert_close(ao.grad, ao2.grad)
    # no error where the other group's mask is: the human's alpha there, the object's on the human mask
    assert float(ah.grad[mo > 0].abs().sum()) == 0.0 and float(ao.grad[mh > 0].abs().sum()) == 0.0


def test_loss_plot_and_csv(tmp_path):
    from stages.optimize.outputs import plot_losses, write_losses_csv

    hist = [{"step": float(i), "total": 1.0 / (i + 1), "rgb": 0.1 * math.exp(-i / 5), "contact": 0.0} for i in range(20)]
    img = plot_losses(hist)
    assert img.dtype == np.uint8 and img.shape[2] == 3 and (img < 250).any()
    text = write_losses_csv(tmp_path / "l.csv", hist).read_text().splitlines()
    assert text[0] == "step,total,rgb,contact" and text[1].startswith("0,1,0.1,")


# ---- the loop on a tiny synthetic scene -------------------------------------------------------

@pytest.fixture(scope="module")
def tiny_ws(tmp_path_factory):
    from stages.optimize.fixture import make_hoi_workspace

    ws = tmp_path_factory.mktemp("hoi")
    truth = make_hoi_workspace(ws, size=48, n_human=1500, n_object=400)
    return ws, truth


def _loop(ws, **cfg):
    from stages.base import StageContext
    from stages.optimize.loop import OptimConfig, Optimization
    from stages.optimize.stage import OptimizeParams, load_inputs

    ctx = StageContext(ws=ws, out=ws / "unused", stage="optimize")
    loaded = load_inputs(ctx, OptimizeParams(), 48)
    extra = cfg.pop("extra_terms", None)
    config = OptimConfig(**{"steps": 5, "sdf_every": 2, "novel_size": 32, **cfg})
    return Optimization(loaded.scene, loaded.targets, config, extra_terms=extra)


def test_gradients_reach_every_group(tiny_ws):
    ws, _ = tiny_ws
    loop = _loop(ws)
    fwd = loop.scene.forward()
    terms, _ = loop.losses(fwd, 0)
    loop.total(terms).backward()
    sc = loop.scene
    for t in (sc.pose.t, sc.pose.rot6d, sc.params.pose, sc.params.transl, sc.human.rgb, sc.object.rgb):
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0


def test_seeded_runs_are_bit_identical_and_resume_continues_exactly(tiny_ws):
    ws, _ = tiny_ws
    a = _loop(ws, seed=3)
    saved = {}
    a.run(on_checkpoint=lambda ck: saved.setdefault(ck["step"], ck), checkpoint_every=2)
    b = _loop(ws, seed=3)
    b.run()
    for k, v in a.scene.state().items():
        assert torch.equal(v, b.scene.state()[k]), k
    assert [r["total"] for r in a.history] == [r["total"] for r in b.history]
    # resume from the step-2 checkpoint reaches the same final state
    c = _loop(ws, seed=3)
    c.load_checkpoint(saved[2])
    assert c.step_index == 2
    c.run()
    for k, v in a.scene.state().items():
        assert torch.equal(v, c.scene.state()[k]), k
    assert [r["total"] for r in c.history] == [r["total"] for r in a.history]


def test_nan_rolls_back_and_halves_learning_rates(tiny_ws):
    ws, _ = tiny_ws

    def poison(loop, fwd, step):  # NaN loss at step 1, NaN gradient at step 3
        x = fwd.object.means.sum()
        if step == 1:
            return x * float("nan")
        if step == 3:
            return (x - x.detach()).abs().sqrt()  # value 0, gradient NaN
        return x * 0.0

    loop = _loop(ws, extra_terms={"poison": poison})
    before = {}
    rows = []
    while loop.step_index < loop.config.steps:
        if loop.step_index in (1, 3):
            before[loop.step_index] = loop.scene.state()
        rows.append(loop.step())
        if loop.step_index - 1 in before:  # the failed step changed nothing
            for k, v in loop.scene.state().items():
                assert torch.equal(v, before[loop.step_index - 1][k]), k
    events = [e for e in loop.events if e["event"] == "rollback"]
    assert [e["step"] for e in events] == [1, 3]
    assert "loss" in events[0]["reason"] and "gradient" in events[1]["reason"]
    assert loop.lr_scale == 0.25
    for step in (1, 3):
        assert rows[step]["rollback"] == 1.0
    assert rows[4]["lr_object_pose"] == pytest.approx(loop.config.lr_object_pose * 0.25 * loop.config.lr_decay, rel=1e-6)
    for v in loop.scene.state().values():
        assert torch.isfinite(v).all()


def test_too_many_rollbacks_fail_cleanly(tiny_ws):
    from stages.base import StageFailed

    ws, _ = tiny_ws
    loop = _loop(ws, max_rollbacks=2, extra_terms={"nan": lambda lp, fwd, step: fwd.object.means.sum() * float("nan")})
    with pytest.raises(StageFailed, match="consecutive non-finite"):
        loop.run()


def test_weights_zero_disable_terms(tiny_ws):
    ws, _ = tiny_ws
    loop = _loop(ws, weights=LossWeights(rgb=0, mask=0, contact=0, collision=0))
    terms, _ = loop.losses(loop.scene.forward(), 0)
    assert all(float(v.detach()) == 0.0 for v in terms.values())


def test_frozen_groups_cache_matches_uncached_forward_and_object_gradients(tiny_ws):
    """lr 0 freezes a group: the cached (no-grad) human equals the live one, object-pose gradients agree."""
    ws, _ = tiny_ws
    live = _loop(ws)
    frozen = _loop(ws, lr_human_pose=0.0, lr_contact_limbs=0.0, lr_gaussians=0.0)
    assert frozen.scene.frozen == {"human_pose", "contact_limbs", "gaussians"}
    grads = []
    for loop in (live, frozen):
        for _ in range(2):  # the second call reads the cache
            fwd = loop.scene.forward()
        terms, _ = loop.losses(fwd, 0)
        loop.total(terms).backward()
        grads.append((fwd.human.means.detach(), loop.scene.pose.t.grad.clone(), loop.scene.pose.rot6d.grad.clone()))
    assert not frozen.scene.params.pose.requires_grad and frozen.scene.human.rgb.grad is None
    for a, b in zip(grads[0], grads[1], strict=True):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)


def test_limb_bones_are_the_limbs_that_carry_the_contact_parts(tiny_ws):
    """BodyModel.limb_bones: a hand gives its arm from the clavicle to the elbow, not the wrist or the
    fingers, and nothing of the trunk or the other side; a foot its leg; a thigh its hip bone; the hips none."""
    ws, _ = tiny_ws
    body = _loop(ws).scene.body
    names = lambda parts: {body.bone_names[b] for b in body.limb_bones(parts)}  # noqa: E731
    right = names(["right hand"])
    assert {"clavicle.R", "upperarm01.R", "lowerarm01.R"} <= right
    assert all(n.endswith(".R") for n in right) and not any(n.startswith(("wrist", "finger", "metacarpal")) for n in right)
    assert names(["left hand", "right hand"]) == right | names(["left hand"])
    assert {"upperleg01.L", "lowerleg01.L"} <= names(["left foot"]) and "foot.L" not in names(["left foot"])
    assert names(["left thigh"]) == {"pelvis.L"}
    assert names(["hips"]) == set() and names([]) == set()


def test_contact_limbs_split_is_a_reparameterization(tiny_ws):
    """Scene(limb_bones=...) poses the same body as the unsplit scene, and the gradient that reaches
    limb_pose is the one the unsplit scene's params.pose rows get (the other rows' gradients unchanged)."""
    from stages.optimize.scene import Scene

    ws, _ = tiny_ws
    split = _loop(ws).scene
    bones = split.limb_bones
    assert len(bones) > 0 and split.groups()["contact_limbs"] == [split.limb_pose]
    ref = Scene(split.body, split.params, split.human, split.object, split.pose.R().detach(), split.pose.world_t().detach(),
                float(split.pose.s()))
    assert len(ref.limb_bones) == 0 and ref.body_params() is ref.params
    w = torch.randn(len(split.human), 3, generator=torch.Generator().manual_seed(0))
    grads = []
    for sc in (split, ref):
        fwd = sc.forward()
        (fwd.human.means * w).sum().backward()
        grads.append((fwd.human.means.detach(), fwd.body.vertices.detach(), sc.params.pose.grad.clone()))
    torch.testing.assert_close(grads[0][0], grads[1][0])
    torch.testing.assert_close(grads[0][1], grads[1][1])
    torch.testing.assert_close(split.limb_pose.grad, grads[1][2][bones])
    assert grads[1][2][bones].abs().sum() > 0 and grads[0][2][bones].abs().sum() == 0
    rest = torch.ones(split.body.n_bones, dtype=torch.bool)
    rest[bones] = False
    torch.testing.assert_close(grads[0][2][rest], grads[1][2][rest])


def test_lr_contact_limbs_moves_only_the_contacting_limbs(tiny_ws):
    """With the rest of the body frozen (lr_human_pose 0), a few steps change only the limb rows of the
    saved pose (Scene.body_params)."""
    ws, _ = tiny_ws
    loop = _loop(ws, lr_human_pose=0.0, lr_contact_limbs=1e-2, lr_gaussians=0.0, steps=3)
    before = loop.scene.body_params().detach().clone()
    loop.run()
    after = loop.scene.body_params().detach()
    moved = (after.pose - before.pose).abs().sum(1) > 0
    assert moved.any() and set(torch.nonzero(moved).flatten().tolist()) <= set(loop.scene.limb_bones.tolist())
    assert torch.equal(after.global_orient, before.global_orient) and torch.equal(after.shape, before.shape)


def test_object_depth_has_its_own_rate(tiny_ws):
    """log_depth is the object_depth group's alone, at lr_object_depth (logged per step); the paper preset
    moves it at the object pose rate; a 0 rate freezes it while the rest of the pose moves."""
    from stages.optimize.stage import OptimizeParams, effective_lrs

    ws, _ = tiny_ws
    loop = _loop(ws, lr_object_depth=3e-3, extra_terms={"pull": lambda lp, fwd, step: (fwd.log_depth - 0.5) ** 2})
    groups = {g["name"]: g["params"] for g in loop.opt.param_groups}
    assert [p is loop.scene.pose.log_depth for p in groups["object_depth"]] == [True]
    assert all(p is not loop.scene.pose.log_depth for p in groups["object_pose"])
    row = loop.step()
    assert row["lr_object_depth"] == pytest.approx(3e-3) and row["lr_object_pose"] == pytest.approx(loop.config.lr_object_pose)
    assert 0 < float(loop.scene.pose.log_depth) <= 3e-3 * 1.01  # Adam's first step: about lr, toward the pull
    frozen = _loop(ws, lr_object_depth=0.0, extra_terms={"pull": lambda lp, fwd, step: (fwd.log_depth - 0.5) ** 2})
    t0 = frozen.scene.pose.t.detach().clone()
    frozen.step()
    frozen.step()
    assert float(frozen.scene.pose.log_depth) == 0.0 and not torch.equal(frozen.scene.pose.t.detach(), t0)
    assert effective_lrs(OptimizeParams())["lr_object_depth"] == OptimizeParams().lr_object_depth == 1e-2
    assert effective_lrs(OptimizeParams(paper_lrs=True))["lr_object_depth"] == 1e-2


def test_object_depth_moves_in_proportion_to_weak_gradients(tiny_ws):
    """The object_depth group's Adam eps (OptimConfig.object_depth_eps): a weak pull (gradient 3e-4, like
    contact's) moves log_depth several times less than a strong one; with Adam's default eps both would
    move at the full rate.  Contact and collision are off: they pull log_depth too, and the pull must be the
    only gradient on it (the image terms cannot see it)."""
    from stages.optimize.loop import OptimConfig
    from stages.optimize.losses import LossWeights

    def moved(weight: float, eps: float) -> float:
        pull = {"pull": lambda lp, fwd, step: weight * (fwd.log_depth - 0.5) ** 2}
        loop = _loop(ws, lr_object_depth=1e-2, object_depth_eps=eps, extra_terms=pull,
                     weights=LossWeights(contact=0.0, collision=0.0))
        for _ in range(3):
            loop.step()
        return float(loop.scene.pose.log_depth)

    ws, _ = tiny_ws
    eps = OptimConfig().object_depth_eps
    assert {g["name"]: g["eps"] for g in _loop(ws).opt.param_groups}["object_depth"] == eps
    weak, strong = moved(3e-4, eps), moved(1.0, eps)
    assert 0 < weak < 0.2 * strong
    assert moved(3e-4, 1e-8) > 0.8 * strong  # plain Adam: scale-free


@pytest.mark.parametrize("term", ["contact", "collision"])
def test_object_grad_scales_only_the_objects_share(tiny_ws, term):
    """OptimConfig.contact_object_grad / collision_object_grad: the term's value and its gradient on the
    body are unchanged, its gradient on the object pose is scaled by the factor (0: it moves only the body)."""
    from stages.optimize.losses import LossWeights

    ws, _ = tiny_ws
    only = LossWeights(rgb=0.0, mask=0.0, appr=0.0, contact=float(term == "contact"), collision=float(term == "collision"))
    grads, values = {}, {}
    for a in (1.0, 0.25, 0.0):
        loop = _loop(ws, weights=only, tau=1.0, **{f"{term}_object_grad": a})
        if term == "collision":  # push the object into the body so that both sides penetrate
            with torch.no_grad():
                centre = loop.scene.forward().body.vertices.mean(0)
                loop.scene.pose.t[:] = centre
        terms, _ = loop.losses(loop.scene.forward(), 0)
        loop.total(terms).backward()
        sc = loop.scene
        values[a] = float(terms[term].detach())
        grads[a] = (sc.pose.t.grad.clone(), sc.pose.log_depth.grad.clone(), sc.params.pose.grad.clone())
    assert values[1.0] > 0 and values[0.25] == pytest.approx(values[1.0]) and values[0.0] == pytest.approx(values[1.0])
    assert grads[1.0][0].abs().sum() > 0 and grads[1.0][1].abs() > 0 and grads[1.0][2].abs().sum() > 0
    for k in (0, 1):
        torch.testing.assert_close(grads[0.25][k], 0.25 * grads[1.0][k])
        assert grads[0.0][k].abs().sum() == 0
    for a in (0.25, 0.0):
        torch.testing.assert_close(grads[a][2], grads[1.0][2])


def test_object_translation_keeps_its_depth_log_depth_moves_it(tiny_ws):
    """ObjectPose.base_t: no gradient reaches t_z (a second channel along the viewing rays, which Adam
    would drive at its full rate); a step on any term leaves it, and only log_depth changes the depth."""
    ws, _ = tiny_ws
    loop = _loop(ws, steps=3)
    tz = float(loop.scene.pose.t[2].detach())
    terms, _ = loop.losses(loop.scene.forward(), 0)
    loop.total(terms).backward()
    g = loop.scene.pose.t.grad
    assert g[2] == 0 and g[:2].abs().sum() > 0
    loop.run()
    pose = loop.scene.pose
    assert float(pose.t[2].detach()) == tz
    assert float(pose.world_t()[2]) == pytest.approx(tz * float(pose.log_depth.exp()))


def test_amodal_mask_lets_an_object_cover_the_human_mask_for_free(tiny_ws):
    """mask_mode "amodal": the object rendered over pixels the image shows as human costs nothing (it may be
    hidden there) and moves no object parameter through the human's silhouette; "composite" charges both
    silhouettes for it.  Masks emptied except the human's, so every object-pose gradient of L_mask comes
    from that overlap."""
    ws, _ = tiny_ws
    only_mask = LossWeights(rgb=0.0, mask=1.0, appr=0.0, contact=0.0, collision=0.0)
    grads = {}
    for mode in ("composite", "amodal"):
        loop = _loop(ws, weights=only_mask, mask_mode=mode)
        t = loop.targets
        with torch.no_grad():  # the human mask: everything the posed object covers in the front view
            obj_alpha = loop._render_alone(loop.scene.forward().rendered_object())
        t.human_mask = (obj_alpha > 0).float()
        t.object_mask = torch.zeros_like(t.human_mask)
        terms, _ = loop.losses(loop.scene.forward(), 0)
        loop.total(terms).backward()
        grads[mode] = loop.scene.pose.t.grad.abs().sum() + loop.scene.pose.log_s.grad.abs().sum()
    assert grads["composite"] > 0
    assert float(grads["amodal"]) == 0.0


def test_object_grad_auto_follows_the_init_depth_source(tmp_path):
    """None (auto): the term's same-body scale (contact 0.03, collision 0.1) when init-object placed the depth
    from the human contact, else the paper's 1; an explicit value wins; negative values are a usage error."""
    from stages.base import UsageError
    from stages.object.pose import PoseFileError, depth_source, read_object_pose
    from stages.optimize.stage import (
        COLLISION_OBJECT_GRAD_SAME_BODY,
        CONTACT_OBJECT_GRAD_SAME_BODY,
        OptimizeParams,
        _validate,
        object_grad,
    )

    assert (CONTACT_OBJECT_GRAD_SAME_BODY, COLLISION_OBJECT_GRAD_SAME_BODY) == (0.03, 0.1)
    for same in (CONTACT_OBJECT_GRAD_SAME_BODY, COLLISION_OBJECT_GRAD_SAME_BODY):
        assert object_grad(None, "human contact", same) == same
        assert object_grad(None, "human contact + floor", same) == object_grad(None, "mirrored contact", same) == same
        for source in (None, "size prior", "depth model", "floor", "size prior + near right hand"):
            assert object_grad(None, source, same) == 1.0
        assert object_grad(0.5, "human contact", same) == 0.5 and object_grad(0.0, None, same) == 0.0
    pose = tmp_path / "pose.json"
    pose.write_text('{"R": [[1,0,0],[0,1,0],[0,0,1]], "t": [0,0,2], "s": 1, "depth_source": "human contact"}')
    assert depth_source(read_object_pose(pose)[3]) == "human contact"
    pose.write_text('{"R": [[1,0,0],[0,1,0],[0,0,1]], "t": [0,0,2], "s": 1}')
    assert depth_source(read_object_pose(pose)[3]) is None
    pose.write_text('{"R": [[1,0,0],[0,1,0],[0,0,1]], "t": [0,0,2], "s": 1, "depth_source": 3}')
    assert depth_source(read_object_pose(pose)[3]) is None  # not a string: no source
    with pytest.raises(PoseFileError, match="not found"):  # one read: a missing file is the pose's error
        read_object_pose(tmp_path / "missing.json")
    with pytest.raises(UsageError, match="--contact-object-grad"):
        _validate(OptimizeParams(contact_object_grad=-1.0))
    with pytest.raises(UsageError, match="--collision-object-grad"):
        _validate(OptimizeParams(collision_object_grad=-1.0))
