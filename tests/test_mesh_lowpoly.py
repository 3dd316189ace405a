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
    p = ShiftParams()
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
