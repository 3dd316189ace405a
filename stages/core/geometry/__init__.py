"""Geometry shared by the optimizer, to-mesh and evaluate: nearest-surface distances, Chamfer,
winding-number inside tests, contact maps, similarity alignment, surface sampling.

``sdf.py`` / ``collision.py`` (signed distances, penetration losses) belong to the optimizer.
Import from the submodules (``from stages.core.geometry.contact import nearest_distance``) or
from here; this package imports only numpy, scipy and torch.
"""

from stages.core.geometry.chamfer import CD_DEFINITION, chamfer_cm, chamfer_report, directed_mean_distance
from stages.core.geometry.contact import contact_f1, contact_vertices, transfer_contact
from stages.core.geometry.nearest import (
    closest_on_mesh,
    closest_point_on_triangles,
    nearest_distance,
    nearest_index,
)
from stages.core.geometry.procrustes import Similarity, icp_similarity, similarity_procrustes
from stages.core.geometry.sampling import as_vf, load_mesh, sample_surface
from stages.core.geometry.winding import inside_fraction, inside_mask, winding_number, winding_number_numpy

__all__ = [
    "CD_DEFINITION", "chamfer_cm", "chamfer_report", "directed_mean_distance",
    "contact_f1", "contact_vertices", "transfer_contact",
    "closest_on_mesh", "closest_point_on_triangles", "nearest_distance", "nearest_index",
    "Similarity", "icp_similarity", "similarity_procrustes",
    "as_vf", "load_mesh", "sample_surface",
    "inside_fraction", "inside_mask", "winding_number", "winding_number_numpy",
]
