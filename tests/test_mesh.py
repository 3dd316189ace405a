"""to-mesh: the contact-consistency shift (closed-form scenes) and the stage end to end on an Anny body."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh

from stages.base import StageContext, UsageError
from stages.core.geometry import closest_on_mesh
from stages.mesh.contact_shift import ShiftParams, contact_consistent_shift, spread_displacement


def sphere(r=0.3, subdiv=4):
    return trimesh.creation.icosphere(subdivisions=subdiv, radius=r)


def plate_with_seam(z: float, half: float = 0.5, n: int = 41) -> trimesh.Trimesh:
    """A square grid plate at height z, split along x = 0 into two halves with duplicated seam vertices."""
    xs = np.linspace(-half, half, n)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    idx = np.arange(X.size).reshape(n, n)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = idx[i, j], idx[i + 1, j], idx[i + 1, j + 1], idx[i, j + 1]
            faces += [[a, b, c], [a, c, d]]
    F = np.array(faces)
    # duplicate the seam column i = n//2 for faces on the right half (a UV seam)
    seam = idx[n // 2]
    dup = {int(v): len(V) + k for k, v in enumerate(seam)}
    V = np.concatenate([V, V[seam]])
    right = V[F].mean(1)[:, 0] > 0
    F[right] = np.vectorize(lambda v: dup.get(int(v), int(v)))(F[right])
    return trimesh.Trimesh(V, F, process=False)


def test_spread_displacement_exact_at_handles_and_local():
    m = plate_with_seam(0.0)
    handles = np.array([np.argmin(np.linalg.norm(m.vertices - [0.1, 0.0, 0.0], axis=1))])
    disp = np.array([[0.0, 0.0, 0.03]])
    D = spread_displacement(m.vertices, m.faces, handles, disp, radius=0.1)
    np.testing.assert_allclose(D[handles], disp, atol=1e-12)
    far = np.linalg.norm(m.vertices[:, :2] - [0.1, 0.0], axis=1) > 0.35
    assert np.abs(D[far]).max() < 1e-4
    assert D[:, 2].max() <= 0.03 + 1e-12 and D[:, 2].min() >= -1e-12  # harmonic: no overshoot


def test_shift_pulls_plate_onto_sphere_smoothly_without_tearing():
    human = sphere()
    obj = plate_with_seam(0.33)  # 3 cm above the sphere's top (z = 0.3)
    h_pts = human.sample(4000, seed=0)
    o_pts = np.asarray(obj.vertices)
    res = contact_consistent_shift(human.vertices, human.faces, obj.vertices, obj.faces, np.asarray(h_pts), o_pts,
                                   ShiftParams(human_shift=0.0, gap=0.0, target="zero"))
    assert len(res.object_handles) > 0 and res.info["contact_gaussians_object"] > 0
    gap = closest_on_mesh(res.object_vertices[res.object_handles], human).distance
    assert gap.max() < 1e-9  # handles lie on the human surface
    assert np.allclose(res.human_vertices, human.vertices)  # human_shift = 0: the human does not move
    # no tearing: seam duplicates move together, edges stretch little
    V0, V1 = obj.vertices, res.object_vertices
    n = 41
    seam_orig = np.arange(n * n).reshape(n, n)[n // 2]
    np.testing.assert_allclose(V1[seam_orig], V1[n * n:], atol=1e-12)
    e = obj.edges_unique
    ratio = np.linalg.norm(V1[e[:, 0]] - V1[e[:, 1]], axis=1) / np.linalg.norm(V0[e[:, 0]] - V0[e[:, 1]], axis=1)
    assert ratio.max() < 1.5 and ratio.min() > 0.5
    # local: the plate's corners do not move
    corners = np.abs(V0[:, :2]).min(1) > 0.45
    assert np.abs(V1[corners] - V0[corners]).max() < 1e-6


def test_shift_moves_human_too_and_nothing_without_contact():
    human = sphere()
    obj = plate_with_seam(0.33)
    res = contact_consistent_shift(human.vertices, human.faces, obj.vertices, obj.faces,
                                   human.vertices, obj.vertices, ShiftParams(human_shift=1.0, target="zero"))
    assert res.info["human_handles"] > 0
    assert res.info["human_handle_gap_after_m"] == pytest.approx(0.001, abs=1e-6)  # the default 1 mm gap
    # ... on the outside: the contact vertices are not inside the object by winding number
    from stages.core.geometry import inside_mask

    assert not inside_mask(res.human_vertices[res.human_handles], (res.object_vertices, obj.faces)).any()
    far = contact_consistent_shift(human.vertices, human.faces, obj.vertices + [0, 0, 0.5], obj.faces,
                                   human.vertices, obj.vertices + [0, 0, 0.5])
    assert far.info["object_handles"] == 0 and far.info["human_handles"] == 0
    np.testing.assert_array_equal(far.object_vertices, obj.vertices + [0, 0, 0.5])


def test_gaussian_gap_target_closes_only_what_the_gaussians_do_not_have():
    human = sphere()
    obj = plate_with_seam(0.33)  # the meshes are 3 cm apart
    # Gaussians on the meshes: they agree with the meshes (3 cm is not contact), so nothing moves
    same = contact_consistent_shift(human.vertices, human.faces, obj.vertices, obj.faces,
                                    np.asarray(human.sample(4000, seed=0)), np.asarray(obj.vertices), ShiftParams())
    assert same.info["object_handles"] > 0
    np.testing.assert_allclose(same.object_vertices, obj.vertices, atol=5e-3)  # vs 3 cm with "zero"
    np.testing.assert_allclose(same.human_vertices, human.vertices, atol=5e-3)
    # human Gaussians 3 cm outside the sphere mesh (the top ones touch the plate): every handle closes the
    # 3 cm the meshes have and the Gaussians do not; where the Gaussians touch, the plate is glued on
    pts = np.asarray(human.sample(4000, seed=0))
    grown = pts * (1.0 + 0.03 / np.linalg.norm(pts, axis=1, keepdims=True))
    glued = contact_consistent_shift(human.vertices, human.faces, obj.vertices, obj.faces, grown,
                                     np.asarray(obj.vertices), ShiftParams(human_shift=0.0, gap=0.0))
    before = closest_on_mesh(obj.vertices[glued.object_handles], human).distance
    after = closest_on_mesh(glued.object_vertices[glued.object_handles], human).distance
    assert len(glued.object_handles) > 0 and after.min() < 0.005
    assert 0.02 < np.median(before - after) < 0.035
    with pytest.raises(ValueError, match="target"):
        contact_consistent_shift(human.vertices, human.faces, obj.vertices, obj.faces, pts, np.asarray(obj.vertices),
                                 ShiftParams(target="glue"))


def test_gaussian_gap_target_still_closes_a_penetration():
    """A plate cutting 3 cm into the sphere, Gaussians on the meshes (they penetrate just as much): the Gaussians'
    gap says "nothing to close", but a handle inside the other mesh is moved out anyway."""
    from stages.core.geometry import inside_fraction

    human = sphere()
    obj = plate_with_seam(0.27)  # 3 cm inside the sphere's top
    res = contact_consistent_shift(human.vertices, human.faces, obj.vertices, obj.faces,
                                   np.asarray(human.sample(4000, seed=0)), np.asarray(obj.vertices),
                                   ShiftParams(human_shift=0.0))
    assert res.info["object_handles"] > 0
    inside_before = inside_fraction(np.asarray(obj.vertices), human)
    inside_after = inside_fraction(res.object_vertices, human)
    assert inside_before > 0.005 and inside_after < 0.1 * inside_before


# ---- the stage ------------------------------------------------------------------------------
def _write_gaussians(path, means, rgb):
    from stages.core.gaussians import Gaussians
    from stages.core.ply import write_ply

    n = len(means)
    g = Gaussians(
        means=torch.as_tensor(means, dtype=torch.float32),
        quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(n, 1),
        log_scales=torch.full((n, 3), -5.0),
        opacity_logits=torch.full((n,), 3.0),
        rgb=torch.as_tensor(np.tile(rgb, (n, 1)), dtype=torch.float32),
    )
    write_ply(path, g)


@pytest.fixture(scope="module")
def hoi_workspace(tmp_path_factory):
    """An Anny body 3 m in front of the camera holding a box 2 cm off its right hand, with Gaussians."""
    from stages.core.body import load_body_model
    from stages.core.camera import Camera
    from stages.object.pose import save_object_pose

    ws = tmp_path_factory.mktemp("ws")
    (ws / "optimize").mkdir()
    (ws / "object").mkdir()
    body = load_body_model("anny")
    params = body.default_params()
    params.transl = torch.tensor([0.0, 0.0, 3.0])
    params.save(ws / "optimize/body.npz")
    with torch.no_grad():
        out = body.forward(params)
    hv = out.vertices.double().numpy()
    hand = out.joints[body.joint_index("right_wrist")].double().numpy()
    # canonical unit-diagonal cube, posed with s = 0.2 m diagonal next to the hand (outside the body)
    cube = trimesh.creation.box(extents=np.ones(3) / np.sqrt(3)).subdivide().subdivide()
    cube.export(ws / "object/mesh.obj")
    half = 0.2 / np.sqrt(3) / 2
    near = hv[np.linalg.norm(hv - hand, axis=1) < 0.15]
    lateral = np.sign(hand[0]) if abs(hand[0]) > 1e-6 else 1.0
    t = np.array([near[:, 0].max() * (lateral > 0) + near[:, 0].min() * (lateral < 0) + lateral * (half + 0.02),
                  hand[1], hand[2]])
    save_object_pose(ws / "optimize/object_pose.json", np.eye(3), t, 0.2)
    (ws / "camera.json").write_text(json.dumps(Camera.from_fov(320, 240).to_dict()))
    _write_gaussians(ws / "optimize/human.ply", hv[::3], (1.0, 0.0, 0.0))
    obj_pts = np.asarray(cube.vertices) * 0.2 + t
    _write_gaussians(ws / "optimize/object.ply", obj_pts, (0.0, 0.0, 1.0))
    return ws, hv, body, t


def _run(ws, tmp_path, **kw):
    from stages.mesh.stage import STAGE, MeshParams

    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    ctx = StageContext(ws=ws, out=out, stage="to-mesh")
    return STAGE.run(ctx, MeshParams(**kw)), out


def test_to_mesh_stage_writes_contact_consistent_coloured_meshes(hoi_workspace, tmp_path):
    from stages.core.geometry import load_mesh

    ws, hv, body, t = hoi_workspace
    result, out = _run(ws, tmp_path, shift_target="zero")  # the paper's gluing
    for rel in ("mesh/human_mesh.obj", "mesh/object_mesh.obj", "mesh/scene.glb", "mesh/preview.png", "mesh/mesh_info.json"):
        assert (out / rel).is_file(), rel
    human = load_mesh(out / "mesh/human_mesh.obj")
    obj = load_mesh(out / "mesh/object_mesh.obj")
    assert len(human.vertices) == len(hv)  # body vertex order kept
    shift = result.info["shift"]
    assert shift["object_handles"] > 0 and shift["human_handles"] > 0
    assert shift["human_handle_gap_after_m"] < 1.5e-3
    # the object now touches the hand: min human->object surface distance ~ 0 (it was ~2 cm)
    before = closest_on_mesh(hv, (np.asarray(trimesh.load(ws / "object/mesh.obj").vertices) * 0.2 + t,
                                  trimesh.load(ws / "object/mesh.obj").faces)).distance.min()
    after = closest_on_mesh(np.asarray(human.vertices), obj).distance.min()
    assert before > 0.01 and after < 1.5e-3
    # colours come from the Gaussians: human red, object blue
    hc = np.asarray(human.visual.vertex_colors)[:, :3]
    oc = np.asarray(obj.visual.vertex_colors)[:, :3]
    assert (hc[:, 0] > 200).all() and (hc[:, 2] < 50).all()
    assert (oc[:, 2] > 200).all() and (oc[:, 0] < 50).all()
    info = json.loads((out / "mesh/mesh_info.json").read_text())
    np.testing.assert_allclose(info["pelvis"], [0.0, 0.0, 3.0], atol=1e-5)
    from PIL import Image

    im = np.asarray(Image.open(out / "mesh/preview.png"))

    assert im.shape[:2] == (384, 1024)  # two 512 x 384 panels (the 320 x 240 camera scaled up)
    assert (im < 250).any()  # something was drawn


def test_to_mesh_direct_backend_keeps_the_gap(hoi_workspace, tmp_path):
    from stages.core.geometry import load_mesh

    ws, hv, _, _ = hoi_workspace
    _run(ws, tmp_path, backend="direct")
    human = load_mesh(tmp_path / "out/mesh/human_mesh.obj")
    obj = load_mesh(tmp_path / "out/mesh/object_mesh.obj")
    np.testing.assert_allclose(human.vertices, hv, atol=1e-5)
    assert closest_on_mesh(np.asarray(human.vertices), obj).distance.min() > 0.01


def test_to_mesh_bad_inputs_are_usage_errors(hoi_workspace, tmp_path):
    import shutil

    ws, *_ = hoi_workspace
    with pytest.raises(UsageError, match="human-shift"):
        _run(ws, tmp_path, human_shift=2.0)
    bad = tmp_path / "bad"
    shutil.copytree(ws, bad)
    (bad / "optimize/object_pose.json").write_text('{"R": [[1,0,0],[0,1,0],[0,0,1]], "t": [0,0,0], "s": -1}')
    with pytest.raises(UsageError, match="scale"):
        _run(bad, tmp_path)
    (bad / "optimize/object_pose.json").unlink()
    with pytest.raises(UsageError, match="tehor optimize"):
        _run(bad, tmp_path)


def test_to_mesh_cli(hoi_workspace, tmp_path):
    import shutil

    from PIL import Image
    from typer.testing import CliRunner

    from tehor_cli.app import app

    ws0, *_ = hoi_workspace
    ws = tmp_path / "cli_ws"
    shutil.copytree(ws0, ws)
    Image.new("RGB", (320, 240)).save(ws / "input.png")
    r = CliRunner().invoke(app, ["to-mesh", str(ws), "--preview-size", "64"])
    assert r.exit_code == 0, r.output
    assert (ws / "mesh/human_mesh.obj").is_file() and (ws / "mesh/scene.glb").is_file()
    assert "up to date" in CliRunner().invoke(app, ["to-mesh", str(ws), "--preview-size", "64"]).output
    bad = CliRunner().invoke(app, ["to-mesh", str(ws), "--backend", "magic"])
    assert bad.exit_code == 2 and "backend" in bad.output


def test_to_mesh_smplx_body_without_model_files_says_so(hoi_workspace, tmp_path):
    import shutil

    from stages.base import BackendUnavailable
    from stages.core.body import BodyParams

    ws0, *_ = hoi_workspace
    ws = tmp_path / "smplx_ws"
    shutil.copytree(ws0, ws)
    BodyParams(model="smplx", pose=torch.zeros(55, 3), shape=torch.zeros(10), global_orient=torch.zeros(3),
               transl=torch.zeros(3)).save(ws / "optimize/body.npz")
    with pytest.raises(BackendUnavailable, match="SMPL-X") as e:
        _run(ws, tmp_path)
    assert "--smplx-dir" in e.value.hint
