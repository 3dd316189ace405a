"""Issue 10 follow-up: the contact shift on a low-poly (8-vertex) object stays local and bounded."""

from __future__ import annotations

import numpy as np
import trimesh

from stages.core.geometry import closest_on_mesh
from stages.mesh.contact_shift import ShiftParams, contact_consistent_shift
from stages.mesh.subdivide import longest_edge, subdivide_to_edge

GAP = 0.02  # the box's near face starts 2 cm off the sphere
HALF = 0.15  # box half-extent (m)


def _scene():
    """A 0.3 m sphere ("human") and an 8-vertex 0.3 m box whose face x = 0.32 is 2 cm off it, with
    dense surface points standing in for the Gaussians."""
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.3)
    box = trimesh.creation.box(extents=[2 * HALF] * 3)
    box.apply_translation([0.3 + GAP + HALF, 0.0, 0.0])
    assert len(box.vertices) == 8
    h_pts = trimesh.sample.sample_surface(sphere, 20000, seed=0)[0]
    o_pts = trimesh.sample.sample_surface(box, 20000, seed=1)[0]
    return sphere, box, h_pts, o_pts


def test_subdivision_keeps_vertices_first_and_interpolates_attributes():
    box = trimesh.creation.box(extents=[0.3, 0.3, 0.3])
    colors = np.random.default_rng(0).random((8, 3))
    ref = subdivide_to_edge(box.vertices, box.faces, 0.02, attributes=colors)
    assert ref.max_edge <= 0.02 < longest_edge(box.vertices, box.faces)
    np.testing.assert_array_equal(ref.vertices[:8], box.vertices)
    np.testing.assert_allclose(ref.attributes[:8], colors)
    assert trimesh.Trimesh(ref.vertices, ref.faces).is_watertight  # shared midpoints: no cracks
    # a midpoint's colour is the mean of its edge's end colours
    a, b = box.faces[0][:2]
    mid = np.argmin(np.linalg.norm(ref.vertices - (box.vertices[a] + box.vertices[b]) / 2, axis=1))
    np.testing.assert_allclose(ref.attributes[mid], (colors[a] + colors[b]) / 2)
    capped = subdivide_to_edge(box.vertices, box.faces, 0.02, max_faces=200)
    assert len(capped.faces) <= 200 and capped.rounds == 2  # 12 -> 48 -> 192, a third round would pass 200


def test_shift_on_low_poly_box_is_local_bounded_and_closes_the_gap():
    sphere, box, h_pts, o_pts = _scene()
    p = ShiftParams(target="zero")  # glue (Gaussians on the meshes agree with them: "gaussians" would not move)
    ref = subdivide_to_edge(box.vertices, box.faces, 0.015)
    res = contact_consistent_shift(sphere.vertices, sphere.faces, ref.vertices, ref.faces, h_pts, o_pts, p)
    move = np.linalg.norm(res.object_vertices - ref.vertices, axis=1)
    assert move.max() <= p.thresh + 1e-9  # no vertex moves more than the contact threshold
    assert np.linalg.norm(res.human_vertices - sphere.vertices, axis=1).max() <= p.thresh + 1e-9
    # away from the contact the box does not move: its back 40 % (>= 18 cm from the contact face) stays put
    far = ref.vertices[:, 0] >= 0.3 + GAP + 1.2 * HALF
    assert far.sum() > 1000 and move[far].max() < 1e-3
    assert move[:8][ref.vertices[:8, 0] > 0.4].max() < 1e-5  # the back corners
    # the near face's corners (8.4 cm off the sphere, not contact points) bend a little with the face;
    # before the refinement they were the handles and each moved 8.3 cm onto the sphere
    assert move[:8].max() < 0.03, move[:8]
    # the contact closes: the surfaces now touch (~ gap), where they were 2 cm apart
    before = closest_on_mesh(sphere.vertices, box).distance.min()
    after = closest_on_mesh(res.human_vertices, (res.object_vertices, ref.faces)).distance.min()
    assert abs(before - GAP) < 1e-3 and after < 1.5e-3
    # the face centre (the contact point) reached the sphere
    centre = np.argmin(np.linalg.norm(ref.vertices - [0.3 + GAP, 0, 0], axis=1))
    assert abs(np.linalg.norm(res.object_vertices[centre]) - 0.3) < 2e-3


def test_unrefined_box_is_still_bounded_by_the_threshold():
    """Without refinement the handles are corners; they may not move farther than the threshold."""
    sphere, box, h_pts, o_pts = _scene()
    res = contact_consistent_shift(sphere.vertices, sphere.faces, box.vertices, box.faces, h_pts, o_pts)
    assert np.linalg.norm(res.object_vertices - box.vertices, axis=1).max() <= ShiftParams().thresh + 1e-9


def test_to_mesh_stage_refines_an_8_vertex_box_and_keeps_it_box_like(tmp_path):
    """The stage on an Anny body holding an 8-vertex box 2 cm off its right hand."""
    import json

    import torch
    from test_mesh import _write_gaussians

    from stages.base import StageContext
    from stages.core.body import load_body_model
    from stages.mesh.stage import STAGE, MeshParams
    from stages.object.pose import save_object_pose

    ws = tmp_path / "ws"
    (ws / "optimize").mkdir(parents=True)
    (ws / "object").mkdir()
    body = load_body_model("anny")
    params = body.default_params()
    params.transl = torch.tensor([0.0, 0.0, 3.0])
    params.save(ws / "optimize/body.npz")
    with torch.no_grad():
        out = body.forward(params)
    hv = out.vertices.double().numpy()
    hand = out.joints[body.joint_index("right_wrist")].double().numpy()
    cube = trimesh.creation.box(extents=np.ones(3) / np.sqrt(3))  # 8 vertices, unit diagonal
    cube.export(ws / "object/mesh.obj")
    s, half = 0.2, 0.2 / np.sqrt(3) / 2
    near = hv[np.linalg.norm(hv - hand, axis=1) < 0.15]
    lateral = 1.0 if hand[0] >= 0 else -1.0
    edge = near[:, 0].max() if lateral > 0 else near[:, 0].min()
    t = np.array([edge + lateral * (half + 0.02), hand[1], hand[2]])
    save_object_pose(ws / "optimize/object_pose.json", np.eye(3), t, s)
    posed = np.asarray(cube.vertices) * s + t
    _write_gaussians(ws / "optimize/human.ply", hv[::3], (1.0, 0.0, 0.0))
    o_pts = trimesh.sample.sample_surface(trimesh.Trimesh(posed, cube.faces), 3000, seed=0)[0]
    _write_gaussians(ws / "optimize/object.ply", o_pts, (0.0, 0.0, 1.0))

    res_dir = tmp_path / "out"
    res_dir.mkdir()
    result = STAGE.run(StageContext(ws=ws, out=res_dir, stage="to-mesh"), MeshParams(shift_target="zero"))
    obj = trimesh.load(res_dir / "mesh/object_mesh.obj", process=False)
    ov = np.asarray(obj.vertices)
    refine = json.loads((res_dir / "mesh/mesh_info.json").read_text())["object_refine"]
    assert refine["faces_before"] == 12 and refine["max_edge_after_m"] <= 0.015
    assert len(ov) > 1000 and len(obj.faces) == refine["faces_after"]
    corner_move = np.linalg.norm(ov[:8] - posed, axis=1)  # canonical vertices first, same order
    assert corner_move.max() <= 0.05 + 1e-6, corner_move
    assert result.info["shift"]["object_max_move_m"] <= 0.05 + 1e-9
    far = np.abs(posed[:, 0] - t[0] - lateral * half) < 1e-6  # the far face's 4 corners
    assert far.sum() == 4 and corner_move[far].max() < 2e-3
    human = trimesh.load(res_dir / "mesh/human_mesh.obj", process=False)
    assert closest_on_mesh(np.asarray(human.vertices), (ov, np.asarray(obj.faces))).distance.min() < 1.5e-3
    oc = np.asarray(obj.visual.vertex_colors)[:, :3]
    assert (oc[:, 2] > 200).all() and (oc[:, 0] < 50).all()  # colours from the (blue) object Gaussians
