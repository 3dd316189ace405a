"""Caption-side speed (issues 6, 8): relation parsing and the L_relation terms.

Rows: rule parsing of one holistic sentence; embedding-matcher load (once per process) and one
clause lookup; ``total_relation_loss`` over all 18 relations, forward and forward + backward on a
synthetic pose.  Median of ``--repeats`` runs after one warm-up.

    .venv/bin/python bench/caption.py
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_HOME", str(ROOT / ".cache" / "hf"))

SENTENCES = [
    ("A woman is playing soccer on a grassy field, dribbling the ball.", "soccer ball"),
    ("A man is seated on a small box with legs crossed.", "small box"),
    ("A player getting ready to catch the frisbee while looking at it.", "frisbee"),
    ("A man holds a box in front of him.", "box"),
]


def median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    import torch

    from stages.caption.relation_parser import RELATIONS, SPEC_BY_NAME, EmbeddingMatcher, parse_relations
    from stages.core.guidance.relations import ObjectBox, RelationGeometry, total_relation_loss

    rows = []
    rows.append(("rules: parse 4 sentences", median_ms(lambda: [parse_relations(s, o, matcher="rules")
                                                                 for s, o in SENTENCES], args.repeats)))
    t0 = time.perf_counter()
    emb = EmbeddingMatcher.get()
    if emb is not None:
        rows.append(("embedding: load model (once)", (time.perf_counter() - t0) * 1e3))
        rows.append(("embedding: one clause lookup", median_ms(lambda: emb.nearest("a man has his eyes on the ball", "ball"),
                                                               args.repeats)))
    else:
        rows.append(("embedding: not installed", float("nan")))

    joints = {k: torch.randn(3, requires_grad=True) for k in (
        "head", "neck", "pelvis", "left_hip", "right_hip", "left_shoulder", "right_shoulder", "left_hand",
        "right_hand", "left_index_tip", "right_index_tip", "left_foot", "right_foot", "left_knee", "right_knee")}
    center = torch.tensor([0.3, 0.2, 2.6], requires_grad=True)
    rels = [{"relation": n, "subject": list(SPEC_BY_NAME[n].subject), "mode": SPEC_BY_NAME[n].mode} for n in RELATIONS]

    def geom():
        return RelationGeometry(joints=joints, head_forward=torch.tensor([0.0, 0.0, -1.0]),
                                box=ObjectBox(center, torch.full((3,), 0.2)), up=torch.tensor([0.0, -1.0, 0.0]))

    rows.append(("L_relation: 18 terms forward", median_ms(lambda: total_relation_loss(rels, geom()), args.repeats)))
    rows.append(("L_relation: 18 terms fwd+bwd", median_ms(lambda: total_relation_loss(rels, geom())[0].backward(),
                                                           args.repeats)))
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, median of {args.repeats}")
    print(f"{'what':38s} {'ms':>10s}")
    for name, ms in rows:
        print(f"{name:38s} {ms:10.2f}")


if __name__ == "__main__":
    main()
