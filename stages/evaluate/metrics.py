"""The paper's metrics (section 4.2) on one sample, with every convention written into the result."""

from __future__ import annotations

import numpy as np

from stages.core.geometry import CD_DEFINITION, chamfer_report, contact_f1, contact_vertices, inside_mask
from stages.core.geometry.contact import NO_CONTACT_POLICIES, transfer_contact
from stages.evaluate.align import Shape, align
from stages.evaluate.gt import GroundTruth


def _surface(s: Shape):
    return (s.v, s.f) if s.is_mesh else s.v


def score_sample(pred_h: Shape, pred_o: Shape, gt: GroundTruth, *, align_mode: str = "root",
                 pred_pelvis: np.ndarray | None = None, n: int = 10000, seed: int = 0, thresh: float = 0.05,
                 no_contact: str = "skip", cd_mode: str = "points", collision_object: Shape | None = None) -> dict:
    """Metrics of one prediction against its GT.

    pred_h / pred_o: the predicted human / object (meshes, or point clouds for the Gaussian-centre
    rows).  ``collision_object``: the object surface the human points are tested against when
    ``pred_o`` is a point cloud (e.g. the posed template mesh); None -> collision not defined.
    Returns the eval.json body: metrics + ``conventions``.
    """
    gt_h, gt_o = Shape(gt.human_v, gt.human_f), Shape(gt.object_v, gt.object_f)
    gt_pelvis = np.asarray(gt.meta["pelvis"], float) if "pelvis" in gt.meta else None
    T, how = align(align_mode, pred_h, pred_o, gt_h, gt_o, pred_pelvis, gt_pelvis, seed=seed)
    ph, po = pred_h.moved(T), pred_o.moved(T)
    coll_obj = po if po.is_mesh else (collision_object.moved(T) if collision_object is not None else None)

    cd_h = chamfer_report(_surface(ph), _surface(gt_h), n=n, seed=seed, mode=cd_mode)
    cd_o = chamfer_report(_surface(po), _surface(gt_o), n=n, seed=seed, mode=cd_mode)
    out: dict = {
        "cd_human_cm": cd_h["cd_cm"],
        "cd_object_cm": cd_o["cd_cm"],
        "cd_human_parts_cm": {"pred_to_gt": cd_h["a_to_b_cm"], "gt_to_pred": cd_h["b_to_a_cm"]},
        "cd_object_parts_cm": {"pred_to_gt": cd_o["a_to_b_cm"], "gt_to_pred": cd_o["b_to_a_cm"]},
    }

    # contact: predicted on the predicted human, scored on the GT human's vertices
    if gt.contact is not None:
        gt_contact, gt_source = gt.contact, "human_contact.npy labels"
    else:
        gt_contact = contact_vertices(gt_h.v, (gt_o.v, gt_o.f), thresh)
        gt_source = f"GT human vertices within {thresh * 100:g} cm of the GT object surface"
    if ph.is_mesh:
        pred_contact = contact_vertices(ph.v, _surface(po), thresh)
        same_topology = len(ph.v) == len(gt_h.v) and ph.f is not None and np.array_equal(ph.f, gt_h.f)
        on_gt = pred_contact if same_topology else transfer_contact(gt_h.v, (ph.v, ph.f), pred_contact)
        c = contact_f1(on_gt, gt_contact, no_contact=no_contact)
        out |= {"contact_precision": c["precision"], "contact_recall": c["recall"], "contact_f1": c["f1"],
                "contact_counts": {"tp": c["tp"], "pred": c["n_pred"], "gt": c["n_gt"],
                                   "pred_on_own_vertices": int(pred_contact.sum())},
                "gt_has_contact": c["gt_has_contact"]}
        transfer = ("none (same topology)" if same_topology else
                    "each GT vertex takes the state of the nearest vertex of the predicted triangle "
                    "closest to it, after alignment")
    else:
        out |= {"contact_precision": None, "contact_recall": None, "contact_f1": None,
                "gt_has_contact": bool(gt_contact.any())}
        transfer = None

    # collision: share of predicted human vertices (or points) inside the predicted object
    if coll_obj is not None:
        inside = inside_mask(ph.v, (coll_obj.v, coll_obj.f))
        out |= {"collision": float(inside.mean()), "collision_percent": 100.0 * float(inside.mean()),
                "collision_vertices": int(inside.sum())}
    else:
        out |= {"collision": None, "collision_percent": None}

    out["conventions"] = {
        "units": "CD in cm; distances in metres elsewhere; world = input camera frame",
        "cd": CD_DEFINITION,
        "cd_sampling": (f"{n} area-uniform surface samples per mesh, numpy default_rng(seed={seed}), same seed for "
                        f"prediction and GT; point clouds used as given; mode={cd_mode} "
                        "(points: sample-to-sample, surface: samples to the exact other surface)"),
        "alignment": how,
        "contact": ({
            "threshold_m": thresh,
            "predicted": f"predicted human vertices within {thresh * 100:g} cm of the predicted object surface "
                         "(exact point-to-triangle distance)",
            "gt": gt_source, "scored_on": "GT human vertices", "topology_transfer": transfer,
            "no_contact_policy": f"{no_contact}: {NO_CONTACT_POLICIES[no_contact]}",
            "f1": "2PR/(P+R); P = TP/#pred (0 if nothing predicted), R = TP/#GT, F1 = 0 when P+R = 0",
        }) if ph.is_mesh else "not defined for Gaussian centres (as in the paper's dagger rows)",
        "collision": ("fraction (and percent) of predicted human vertices with generalized winding number > 0.5 "
                      "w.r.t. the predicted object mesh (open meshes allowed)" if coll_obj is not None
                      else "not computed: no object surface"),
    }
    return out
