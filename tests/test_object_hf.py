"""init-object's transformers paths (Grounded-SAM masks, monocular depth) on tiny random-weight models.

The models are built from configs and saved with save_pretrained into tmp folders, then loaded by
the stage through --dino-model / --sam-model / --depth-model (no download).  This proves the
wiring, not the quality.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from stages.core.imageio import read_mask, write_mask, write_rgb
from stages.core.mesh_io import save_mesh
from stages.object.fixture import make_object_scene

runner = CliRunner()
WORDS = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "box", "ball", "a", "human", "person", "chair", "cup", "bottle"]


def make_tiny_grounding_dino(path):
    import torch
    from transformers import (
        BertConfig,
        BertTokenizer,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessor,
        GroundingDinoProcessor,
        SwinConfig,
    )

    torch.manual_seed(0)
    path.mkdir(parents=True)
    (path / "vocab.txt").write_text("\n".join(WORDS) + "\n")
    tok = BertTokenizer(str(path / "vocab.txt"))
    backbone = SwinConfig(embed_dim=16, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1], window_size=4, image_size=64,
                          patch_size=4, out_features=["stage2", "stage3", "stage4"])
    text = BertConfig(vocab_size=len(WORDS), hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                      intermediate_size=64, max_position_embeddings=64)
    cfg = GroundingDinoConfig(backbone_config=backbone, text_config=text, d_model=32, encoder_layers=1, decoder_layers=2,
                              encoder_ffn_dim=32, decoder_ffn_dim=32, encoder_attention_heads=2, decoder_attention_heads=2,
                              num_queries=10, num_feature_levels=3, encoder_n_points=2, decoder_n_points=2, max_text_len=32,
                              use_timm_backbone=False)
    GroundingDinoForObjectDetection(cfg).save_pretrained(str(path))
    proc = GroundingDinoProcessor(image_processor=GroundingDinoImageProcessor(size={"shortest_edge": 64, "longest_edge": 64}),
                                  tokenizer=tok)
    proc.save_pretrained(str(path))
    return path


def make_tiny_sam(path):
    import torch
    from transformers import (
        SamConfig,
        SamImageProcessor,
        SamMaskDecoderConfig,
        SamModel,
        SamProcessor,
        SamPromptEncoderConfig,
        SamVisionConfig,
    )

    torch.manual_seed(0)
    vision = SamVisionConfig(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64, image_size=64,
                             patch_size=8, output_channels=16, window_size=4, global_attn_indexes=[1], mlp_dim=64,
                             num_pos_feats=8)
    prompt = SamPromptEncoderConfig(hidden_size=16, image_size=64, patch_size=8, mask_input_channels=4)
    decoder = SamMaskDecoderConfig(hidden_size=16, num_hidden_layers=2, num_attention_heads=2, mlp_dim=32, iou_head_hidden_dim=16)
    SamModel(SamConfig(vision_config=vision, prompt_encoder_config=prompt, mask_decoder_config=decoder)).save_pretrained(str(path))
    SamProcessor(image_processor=SamImageProcessor(size={"longest_edge": 64}, pad_size={"height": 64, "width": 64},
                                                   mask_size={"longest_edge": 16}, mask_pad_size={"height": 16, "width": 16})
                 ).save_pretrained(str(path))
    return path


def make_tiny_depth_anything(path, metric: bool = True):
    import torch
    from transformers import (
        DepthAnythingConfig,
        DepthAnythingForDepthEstimation,
        Dinov2Config,
        DPTImageProcessor,
    )

    torch.manual_seed(0)
    backbone = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64, image_size=56,
                            patch_size=14, out_features=["stage1", "stage2", "stage3", "stage4"], reshape_hidden_states=False)
    cfg = DepthAnythingConfig(backbone_config=backbone, neck_hidden_sizes=[16, 16, 32, 32], fusion_hidden_size=16,
                              head_hidden_size=8, reassemble_hidden_size=32,
                              depth_estimation_type="metric" if metric else "relative", max_depth=10)
    DepthAnythingForDepthEstimation(cfg).save_pretrained(str(path))
    DPTImageProcessor(size={"height": 56, "width": 56}, keep_aspect_ratio=False, ensure_multiple_of=14).save_pretrained(str(path))
    return path


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny-hf")
    return {
        "dino": make_tiny_grounding_dino(root / "dino"),
        "sam": make_tiny_sam(root / "sam"),
        "depth": make_tiny_depth_anything(root / "depth"),
        "depth_rel": make_tiny_depth_anything(root / "depth-rel", metric=False),
    }


def _workspace(tmp_path, caption):
    sc = make_object_scene(2)
    ws = tmp_path / "ws"
    ws.mkdir()
    write_rgb(ws / "input.png", sc.image)
    K = sc.K
    h, w = sc.mask.shape
    (ws / "camera.json").write_text(json.dumps({"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "width": w, "height": h}))
    (ws / "caption.json").write_text(json.dumps(caption))
    save_mesh(sc.mesh, tmp_path / "object.obj")
    return ws, sc


def _cli(*args):
    from tehor_cli.app import app

    return runner.invoke(app, [str(a) for a in args])


def test_grounded_sam_backend_end_to_end(tmp_path, tiny_models):
    ws, sc = _workspace(tmp_path, {"object": "ball", "holistic": "", "contact": []})
    human = np.zeros(sc.mask.shape, bool)
    human[:, :20] = True
    (ws / "masks").mkdir()
    write_mask(ws / "masks/human.png", human)
    r = _cli("init-object", ws, "--dino-model", tiny_models["dino"], "--sam-model", tiny_models["sam"],
             "--primitive", "auto", "--gaussians", 300, "--refine-steps", 0, "--rotations", 64)
    assert r.exit_code == 0, r.output
    m = read_mask(ws / "masks/object.png")
    assert m.shape == sc.mask.shape and m.any() and not (m & human).any()
    rec = json.loads((ws / "manifest.json").read_text())["stages"]["init-object"]
    assert "grounded-sam" in json.dumps(rec) and "ball." in json.dumps(rec)


def test_grounded_sam_needs_a_prompt(tmp_path, tiny_models):
    ws, _ = _workspace(tmp_path, {"object": None, "holistic": "", "contact": []})
    (ws / "caption.json").unlink()
    r = _cli("init-object", ws, "--dino-model", tiny_models["dino"], "--sam-model", tiny_models["sam"])
    assert r.exit_code == 2 and "--prompt" in r.output


def test_grounded_sam_rejects_a_folder_without_weights(tmp_path, tiny_models):
    ws, _ = _workspace(tmp_path, {"object": "ball", "holistic": "", "contact": []})
    (tmp_path / "empty").mkdir()
    r = _cli("init-object", ws, "--dino-model", tmp_path / "empty", "--sam-model", tiny_models["sam"])
    assert r.exit_code == 3 and "cannot load" in r.output and "Traceback" not in r.output


def test_depth_backend_metric_without_human(tmp_path, tiny_models):
    from stages.object.depth import predict_depth

    ws, sc = _workspace(tmp_path, {"object": "box", "holistic": "", "contact": []})
    write_mask(tmp_path / "mask.png", sc.mask)
    r = _cli("init-object", ws, "--mask", tmp_path / "mask.png", "--mesh", tmp_path / "object.obj",
             "--depth-model", tiny_models["depth"], "--gaussians", 300, "--refine-steps", 0, "--rotations", 64)
    assert r.exit_code == 0, r.output
    pose = json.loads((ws / "object/pose.json").read_text())
    assert pose["source"] == "depth" and pose["depth_source"] == "depth model"
    # the posed object's visible surface sits at the predicted depth (median over the mask)
    pred = predict_depth(sc.image, tiny_models["depth"])
    from stages.object.raster import render_mesh

    R, t, s = np.array(pose["R"]), np.array(pose["t"]), pose["s"]
    rend = render_mesh(s * np.asarray(sc.mesh.vertices) @ R.T + t, np.asarray(sc.mesh.faces), sc.K, 192, 192)
    both = rend.alpha & sc.mask
    assert abs(np.median(rend.depth[both]) - np.median(pred.depth[both])) < 0.03 * np.median(pred.depth[both])


def test_depth_alignment_to_the_human(tmp_path, tiny_models):
    """Relative (inverse) and metric predictions are both fitted to the human's metric depth."""
    from stages.object.depth import DepthPrediction, align_depth

    ref = np.full((20, 20), np.inf, np.float32)
    ref[5:15, 5:15] = 3.0 + np.linspace(0, 0.5, 10)[None, :]
    true_disp = 1.0 / np.where(np.isfinite(ref), ref, 3.0)
    pred_inv = DepthPrediction((2.0 * true_disp + 0.1).astype(np.float32), "inverse", "x")
    d, info = align_depth(pred_inv, ref)
    m = np.isfinite(ref)
    np.testing.assert_allclose(d[m], ref[m], rtol=1e-4)
    pred_metric = DepthPrediction((np.where(m, ref, 3.0) / 2.5).astype(np.float32), "metric", "x")
    d2, info2 = align_depth(pred_metric, ref)
    np.testing.assert_allclose(d2[m], ref[m], rtol=1e-5)
    assert abs(info2["scale"] - 2.5) < 1e-4 and info["aligned"]
    assert align_depth(pred_inv, None)[0] is None  # relative depth cannot be made metric alone


def test_relative_depth_model_without_human_falls_back(tmp_path, tiny_models):
    ws, sc = _workspace(tmp_path, {"object": "box", "holistic": "", "contact": []})
    write_mask(tmp_path / "mask.png", sc.mask)
    r = _cli("init-object", ws, "--mask", tmp_path / "mask.png", "--mesh", tmp_path / "object.obj",
             "--depth-model", tiny_models["depth_rel"], "--gaussians", 300, "--refine-steps", 0, "--rotations", 64)
    assert r.exit_code == 0, r.output
    pose = json.loads((ws / "object/pose.json").read_text())
    assert pose["depth_source"] == "size prior"


def test_depth_model_folder_without_weights(tmp_path):
    ws, sc = _workspace(tmp_path, {"object": "box", "holistic": "", "contact": []})
    (tmp_path / "empty").mkdir()
    write_mask(tmp_path / "mask.png", sc.mask)
    r = _cli("init-object", ws, "--mask", tmp_path / "mask.png", "--depth-model", tmp_path / "empty")
    assert r.exit_code == 3 and "--depth-model" in r.output and "Traceback" not in r.output


def test_depth_backend_aligned_to_the_human(tmp_path, tiny_models):
    """Metric prediction scaled onto the human's depth: the object's visible surface lands at the human's depth scale."""
    import torch

    from stages.core.body import load_body_model

    body = load_body_model("anny")
    params = body.default_params()
    params.transl = torch.tensor([0.0, 0.0, 3.0])
    ws, sc = _workspace(tmp_path, {"object": "box", "holistic": "", "contact": []})
    (ws / "human").mkdir()
    params.save(ws / "human/body.npz")
    write_mask(tmp_path / "mask.png", sc.mask)
    r = _cli("init-object", ws, "--mask", tmp_path / "mask.png", "--mesh", tmp_path / "object.obj",
             "--depth-model", tiny_models["depth"], "--gaussians", 300, "--refine-steps", 0, "--rotations", 64)
    assert r.exit_code == 0, r.output
    info = json.loads((ws / "manifest.json").read_text())["stages"]["init-object"]["info"]
    assert info["depth_model"]["aligned"] and info["depth_source"] == "depth model"
    # the tiny model predicts a near-constant depth, so after alignment everything sits near the human (z ~ 3 m)
    t_z = json.loads((ws / "object/pose.json").read_text())["t"][2]
    assert 2.0 < t_z < 4.5
