"""Refine a mesh before the contact shift so its handles are local surface points.

A low-poly object (an 8-vertex box) has only corner vertices: the vertex nearest a contact
Gaussian is a corner up to half an edge away, and moving it drags a whole face.  Splitting every
triangle 1-to-4 (shared edge midpoints, so the mesh stays crack-free) until no edge is longer than
``max_edge`` makes the handles lie on the contact patch itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Refined:
    """vertices (V',3): the input's V vertices first (same order), then edge midpoints; faces (F',3);
    attributes (V',C) or None (linearly interpolated); max_edge: longest edge after refinement (m)."""

    vertices: np.ndarray
    faces: np.ndarray
    attributes: np.ndarray | None
    max_edge: float
    rounds: int


def longest_edge(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Longest triangle edge (same unit as vertices); 0 for an empty mesh."""
    if len(faces) == 0:
        return 0.0
    tri = vertices[faces]
    return float(np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2).max())


def subdivide_to_edge(vertices: np.ndarray, faces: np.ndarray, max_edge: float, max_faces: int = 200_000,
                      attributes: np.ndarray | None = None) -> Refined:
    """Uniform 1-to-4 subdivision of vertices (V,3), faces (F,3) until every edge <= ``max_edge``, or until
    one more round would exceed ``max_faces`` faces.  ``attributes`` (V,C) (e.g. colours) are interpolated."""
    from trimesh.remesh import subdivide

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    a = None if attributes is None else np.asarray(attributes, np.float64)
    rounds = 0
    edge = longest_edge(v, f)
    while edge > max_edge and 4 * len(f) <= max_faces:
        if a is None:
            v, f = subdivide(v, f)
        else:
            v, f, attr = subdivide(v, f, vertex_attributes={"a": a})
            a = np.asarray(attr["a"], np.float64)
        f = np.asarray(f, np.int64)
        rounds += 1
        edge = longest_edge(v, f)
    return Refined(np.asarray(v, np.float64), f, a, edge, rounds)
