"""SMPL-X body model on a random-weight model file (real layout): our forward and the Multi-HMR-style
parameter import match the smplx package's own forward; joints, COCO-17, Gaussians work on it."""

from __future__ import annotations

import pytest
import torch
from fixtures_human import fake_smplx_model

smplx = pytest.importorskip("smplx")


@pytest.fixture(scope="module")
def smplx_setup(tmp_path_factory):
    from stages.core.body import load_body_model

    folder = fake_smplx_model(tmp_path_factory.mktemp("smplx"))
    ref = smplx.SMPLX(str(folder / "SMPLX_NEUTRAL.npz"), ext="npz", use_pca=False, flat_hand_mean=True, num_betas=10,
                      num_expression_coeffs=10)
    return load_body_model("smplx", smplx_dir=folder), ref


def test_import_params_and_forward_match_smplx(smplx_setup):
    body, ref = smplx_setup
    g = torch.Generator().manual_seed(0)
    d = {
        "global_orient": torch.randn(3, generator=g) * 0.5 + torch.tensor([3.14159, 0.0, 0.0]),  # camera frame
        "body_pose": torch.randn(63, generator=g) * 0.3,
        "left_hand_pose": torch.randn(45, generator=g) * 0.2,
        "right_hand_pose": torch.randn(45, generator=g) * 0.2,
        "jaw_pose": torch.randn(3, generator=g) * 0.1,
        "betas": torch.randn(10, generator=g),
        "expression": torch.randn(10, generator=g),
        "transl": torch.tensor([0.1, -0.2, 3.0]),
    }
    with torch.no_grad():
        expect = ref(**{k: v[None] for k, v in d.items()}).vertices[0]
    params = body.params_from_smplx({k: v.numpy() for k, v in d.items()})
    body.check_params(params)
    out = body.forward(params)
    assert (out.vertices - expect).abs().max() < 1e-4
    assert out.joints.shape == (55 + 16, 3) and body.keypoints_coco17(out).shape == (17, 3)
    wb = body.keypoints(out)  # WHOLEBODY: finger joints from the rig, tips / toes / heels from smplx's vertex ids
    assert wb.shape == (65, 3) and bool(body.keypoints_defined.all())
    from stages.core.body import WHOLEBODY

    assert torch.equal(wb[WHOLEBODY.index("left_index1")], out.joints[body.joint_index("left_index1")])
    assert body.joint_index("left_wrist") == 20 and body.joint_index("spine") == 6


def test_smplx_gradients_and_gaussians(smplx_setup):
    from stages.core.body import HumanGaussians

    body, _ = smplx_setup
    p = body.default_params()
    p.transl = torch.tensor([0.0, 0.0, 3.0])
    p.requires_grad_(True)
    out = body.forward(p)
    out.vertices.pow(2).sum().backward()
    for name, t in p.tensors().items():
        assert torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0, name
    hg = HumanGaussians.create(body, n=500)
    a, b = hg.posed(p.detach()), hg.posed_reference(p.detach())
    assert torch.allclose(a.means, b.means, atol=1e-5)
    assert len(body.part_vertices("left hand")) > 0


def test_init_human_imports_smplx_params(tmp_path, smplx_setup):
    import json

    import numpy as np

    from stages.core.body import BodyParams, HumanGaussians, load_body_model
    from stages.core.camera import Camera
    from stages.core.imageio import write_rgb
    from stages.human.stage import STAGE, HumanParams
    from tehor_cli.runner import run_stage

    body, ref = smplx_setup
    folder = tmp_path / "model"
    folder.mkdir()
    fake_smplx_model(folder)
    ws = tmp_path / "ws"
    ws.mkdir()
    write_rgb(ws / "input.png", np.full((96, 72, 3), 0.5, np.float32))
    (ws / "camera.json").write_text(json.dumps({**Camera.from_fov(72, 96).to_dict(), "source": "test"}))
    d = {"global_orient": [np.pi, 0.0, 0.0], "body_pose": (0.1 * np.ones((1, 63))).tolist(), "betas": [[0.5] * 10],
         "transl": [0.0, 0.0, 3.0]}
    params_file = tmp_path / "multihmr.json"
    params_file.write_text(json.dumps(d))
    run_stage(STAGE, ws, HumanParams(smplx_params=params_file, smplx_dir=str(folder), n_gaussians=300))
    p = BodyParams.load(ws / "human/body.npz")
    assert p.model == "smplx"
    smplx_body = load_body_model("smplx", smplx_dir=folder)
    with torch.no_grad():
        expect = ref(global_orient=torch.tensor([[np.pi, 0.0, 0.0]], dtype=torch.float32),
                     body_pose=torch.full((1, 63), 0.1), betas=torch.full((1, 10), 0.5),
                     transl=torch.tensor([[0.0, 0.0, 3.0]])).vertices[0]
    assert (smplx_body.forward(p).vertices - expect).abs().max() < 1e-4
    hg = HumanGaussians.load(ws / "human/gaussians.ply", ws / "human/binding.npz", smplx_body)
    assert len(hg) == 300
    assert (ws / "human/keypoints.json").is_file() and (ws / "masks/human.png").is_file()
