"""The init-human stage end to end on a small synthetic person (tiny settings), its outputs and
error paths, and the CLI command's exit codes."""

from __future__ import annotations

import json

import fixtures_human
import numpy as np
import pytest
import torch

from stages.base import BackendUnavailable, UsageError
from stages.core.imageio import write_mask, write_rgb

anny_body = pytest.fixture(scope="session")(fixtures_human.anny)

TINY = dict(n_gaussians=3000, steps=10, silhouette_steps=3, starts=1, global_steps=5, probe_steps=5)


@pytest.fixture(scope="module")
def person(anny_body):
    return fixtures_human.synthetic_person(anny_body, width=150, height=200, n=8000)


def _workspace(tmp_path, person, with_files=True):
    ws = tmp_path / "ws"
    ws.mkdir()
    write_rgb(ws / "input.png", person["image"])
    (ws / "camera.json").write_text(json.dumps({**person["camera"].to_dict(), "source": "test"}))
    files = {}
    if with_files:
        files["keypoints"] = tmp_path / "kp.json"
        files["keypoints"].write_text(json.dumps({"keypoints": person["keypoints"].reshape(-1).tolist()}))
        files["mask"] = write_mask(tmp_path / "mask.png", person["mask"])
    return ws, files


def test_stage_writes_every_output(tmp_path, person, anny_body):
    from stages.core.body import BodyParams, HumanGaussians
    from stages.core.imageio import read_mask, read_rgb
    from stages.human.stage import OUTPUTS, STAGE, HumanParams
    from tehor_cli.runner import run_stage

    ws, files = _workspace(tmp_path, person)
    run_stage(STAGE, ws, HumanParams(keypoints=files["keypoints"], mask=files["mask"], **TINY))
    for rel in OUTPUTS:
        assert (ws / rel).is_file(), rel
    params = BodyParams.load(ws / "human/body.npz")
    anny_body.check_params(params)
    assert 2.0 < float(params.transl[2]) < 5.0  # in front of the camera, roughly where the person is
    hg = HumanGaussians.load(ws / "human/gaussians.ply", ws / "human/binding.npz", anny_body)
    assert len(hg) == 3000
    g = hg.posed(params)
    assert (g.means[:, 2] > 1.0).all()
    # colours come from the image: not the grey default, and the blue shirt shows on the chest
    chest = hg.part_mask("chest")
    assert hg.rgb[chest].mean(0)[2] > hg.rgb[chest].mean(0)[0] + 0.15
    assert np.array_equal(read_mask(ws / "masks/human.png"), person["mask"])
    rec = json.loads((ws / "human/keypoints.json").read_text())
    assert rec["source"] == "file" and len(rec["keypoints"]) == 65 and len(rec["fitted"]) == 65
    assert rec["format"] == "wholebody65" and all(c == 0 for _, _, c in rec["keypoints"][17:])  # a COCO-17 input
    prev = read_rgb(ws / "human/preview.png")
    assert prev.shape == (200, 300, 3)
    manifest = json.loads((ws / "manifest.json").read_text())
    assert "init-human" in json.dumps(manifest)


def test_keypoints_only_uses_fitted_silhouette_as_mask(tmp_path, person):
    from stages.core.imageio import read_mask
    from stages.human.stage import STAGE, HumanParams
    from tehor_cli.runner import run_stage

    ws, files = _workspace(tmp_path, person)
    run_stage(STAGE, ws, HumanParams(keypoints=files["keypoints"], **TINY))
    m = read_mask(ws / "masks/human.png")
    iou = (m & person["mask"]).sum() / (m | person["mask"]).sum()
    assert iou > 0.5


def test_missing_keypoints_and_models_are_clear_errors(tmp_path, person):
    from stages.human import mediapipe_backend
    from stages.human.stage import STAGE, HumanParams
    from tehor_cli.runner import run_stage

    ws, files = _workspace(tmp_path, person)
    if not mediapipe_backend.available():
        with pytest.raises(BackendUnavailable, match="--keypoints") as e:
            run_stage(STAGE, ws, HumanParams(mask=files["mask"], **TINY))
        assert e.value.exit_code == 3 and "mediapipe" in (e.value.hint or "").lower()
    params = tmp_path / "smplx.npz"
    np.savez(params, body_pose=np.zeros(63), global_orient=np.zeros(3), betas=np.zeros(10), transl=np.zeros(3))
    with pytest.raises(BackendUnavailable, match="smplx-dir"):
        run_stage(STAGE, ws, HumanParams(smplx_params=params, **TINY))
    with pytest.raises(UsageError, match="backend"):
        run_stage(STAGE, ws, HumanParams(backend="magic", keypoints=files["keypoints"]))
    bad = tmp_path / "mask_bad.png"
    write_mask(bad, np.zeros((50, 50), bool))
    with pytest.raises(UsageError, match="aspect ratio"):
        run_stage(STAGE, ws, HumanParams(keypoints=files["keypoints"], mask=bad, **TINY))
    empty = tmp_path / "empty.png"
    write_mask(empty, np.zeros((200, 150), bool))
    with pytest.raises(UsageError, match="empty"):
        run_stage(STAGE, ws, HumanParams(keypoints=files["keypoints"], mask=empty, **TINY))


def test_cli_exit_codes(tmp_path, person):
    from typer.testing import CliRunner

    from tehor_cli.app import app

    ws, files = _workspace(tmp_path, person)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"keypoints": [1, 2, 3]}))
    r = CliRunner().invoke(app, ["init-human", str(ws), "--keypoints", str(bad)])
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output
    r = CliRunner().invoke(app, ["init-human", str(ws), "--keypoints", str(files["keypoints"]),
                                 "--smplx-dir", str(tmp_path / "none")])
    assert r.exit_code == 3, r.output


def test_colouring_prefers_visible_pixels(anny_body, person):
    from stages.core.body import HumanGaussians
    from stages.human.colouring import colour_anchors

    hg = HumanGaussians.create(anny_body, n=3000, seed=1)
    img = np.zeros((200, 150, 3), np.float32)
    img[..., 0] = 1.0  # a red image
    cam = person["camera"]
    rgb, visible = colour_anchors(hg, person["params"], img, None, cam)
    assert 0.2 < visible.mean() < 0.7  # the front half, roughly
    assert torch.allclose(rgb[:, 0], torch.ones(len(hg)), atol=1e-4)  # hidden ones filled from visible ones
    assert rgb[:, 1:].abs().max() < 1e-4


def test_import_gaussians_skips_colouring(tmp_path, person, anny_body):
    from stages.core.body import HumanGaussians
    from stages.human.stage import STAGE, HumanParams
    from tehor_cli.runner import run_stage

    src = HumanGaussians.create(anny_body, n=800, seed=4)
    src.rgb = torch.tensor([0.1, 0.8, 0.2]).expand(800, 3).clone()
    ply = tmp_path / "lhm.ply"
    from stages.core.ply import write_ply

    write_ply(ply, src.canonical().detach())
    ws, files = _workspace(tmp_path, person)
    run_stage(STAGE, ws, HumanParams(keypoints=files["keypoints"], mask=files["mask"], gaussians=ply, **TINY))
    hg = HumanGaussians.load(ws / "human/gaussians.ply", ws / "human/binding.npz", anny_body)
    assert len(hg) == 800
    assert torch.allclose(hg.rgb, src.rgb, atol=1e-5)  # colours kept, not re-sampled from the image
    manifest = json.loads((ws / "manifest.json").read_text())
    assert "imported 800" in json.dumps(manifest)


def test_caption_hints_the_pose_family_and_bad_families_are_usage_errors(tmp_path, person):
    from stages.human.stage import STAGE, HumanParams
    from tehor_cli.runner import run_stage

    ws, files = _workspace(tmp_path, person)
    (ws / "caption.json").write_text(json.dumps({"object": "chair", "description": "A person is sitting on a chair.",
                                                 "contact": ["hips"]}))
    run_stage(STAGE, ws, HumanParams(keypoints=files["keypoints"], mask=files["mask"],
                                     pose_starts="standing,sitting", **TINY))
    manifest = json.dumps(json.loads((ws / "manifest.json").read_text()))
    assert '"caption_hints": ["sitting"]' in manifest
    assert '"pose_family": "' in manifest
    with pytest.raises(UsageError, match="pose-starts"):
        run_stage(STAGE, ws, HumanParams(keypoints=files["keypoints"], pose_starts="standing,flying", **TINY))


def test_body_params_imports_a_tehor_body_and_skips_the_fit(tmp_path, person, anny_body):
    from stages.core.body import BodyParams
    from stages.human.stage import STAGE, HumanParams
    from tehor_cli.runner import run_stage

    ws, files = _workspace(tmp_path, person)
    given = person["params"]
    src = tmp_path / "gt_body.npz"
    given.save(src)
    run_stage(STAGE, ws, HumanParams(body_params=src, mask=files["mask"], **TINY))  # no keypoints: no fit
    got = BodyParams.load(ws / "human/body.npz")
    for k in ("pose", "shape", "global_orient", "transl"):
        assert torch.equal(getattr(got, k), getattr(given, k).float()), k
    manifest = json.dumps(json.loads((ws / "manifest.json").read_text()))
    assert "imported gt_body.npz (anny)" in manifest
    rec = json.loads((ws / "human/keypoints.json").read_text())
    assert rec["source"] == "fitted"  # projected from the imported body


def test_body_params_errors_are_one_line_usage_errors(tmp_path, person, anny_body):
    from stages.core.body import BodyParams
    from stages.human.stage import STAGE, HumanParams
    from tehor_cli.runner import run_stage

    ws, files = _workspace(tmp_path, person)
    with pytest.raises(UsageError, match="no such file"):
        run_stage(STAGE, ws, HumanParams(body_params=tmp_path / "missing.npz", **TINY))
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(b"not a zip")
    with pytest.raises(UsageError, match="not a readable body.npz"):
        run_stage(STAGE, ws, HumanParams(body_params=corrupt, **TINY))
    p = person["params"]
    wrong = tmp_path / "wrong.npz"
    BodyParams(p.model, pose=p.pose[:5], shape=p.shape, global_orient=p.global_orient, transl=p.transl).save(wrong)
    with pytest.raises(UsageError, match="pose has shape"):
        run_stage(STAGE, ws, HumanParams(body_params=wrong, **TINY))
    good = tmp_path / "good.npz"
    p.save(good)
    with pytest.raises(UsageError, match="pass one of them"):
        run_stage(STAGE, ws, HumanParams(body_params=good, smplx_params=good, **TINY))
    with pytest.raises(UsageError, match="--body-model is smplx"):
        run_stage(STAGE, ws, HumanParams(body_params=good, body_model="smplx", **TINY))
    with pytest.raises(UsageError, match="--backend fit"):
        run_stage(STAGE, ws, HumanParams(backend="fit", body_params=good, keypoints=files["keypoints"], **TINY))
    assert not (ws / "human").exists()  # nothing was written by the failed runs


def test_cli_body_params_bad_file_exits_2(tmp_path, person):
    from typer.testing import CliRunner

    from tehor_cli.app import app

    ws, _ = _workspace(tmp_path, person)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"\0" * 10)
    r = CliRunner().invoke(app, ["init-human", str(ws), "--body-params", str(bad)])
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output and "body.npz" in r.output
