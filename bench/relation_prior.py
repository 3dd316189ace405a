"""The text relation prior (issue 8) on the synthetic HOI benchmark.  The prior acts in two places:
init-object's near-relation depth cue (``init-object --relation``) and L_relation in optimize
(``optimize --relation``).  Three variants per scene (``VARIANTS``): ``off`` (relations used nowhere),
``init`` (the init cue only, optimize ``--relation off``) and ``auto`` (both, the default), each from the
init stages' state and from that state with the object's depth scaled along its viewing rays (x0.75 /
x1.3: the image is unchanged, only a wrong depth cue such as a monocular depth model or a size prior
would do this), then to-mesh and the root-aligned metrics.

Uses the workspaces of ``bench/hoi.py`` (same ``--work``; scenes that have not been run there are run
first, at the same ``--size`` / ``--steps``).  Each variant runs in a copy under ``WORK/relation_prior/``.
Writes ``docs/relation_prior.{json,md}``: mean CD_object per (scene group, depth factor) for each
variant, the ratios auto / off (the whole prior) and auto / init (L_relation alone), and every scene's
numbers.  Contact scenes run at factor 1, off and auto only: with contact parts the contact relations
are left to L_contact (and the init cue has no near relation to use), so they show whether anything
else the prior does leaks in.

    .venv/bin/python bench/relation_prior.py --size 256 --steps 80            # 12 scenes, as make bench-hoi
    .venv/bin/python bench/relation_prior.py --size 256 --steps 80 --factors 1.0
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hoi import ROOT, scene_list  # noqa: E402  (also sets the cache / offline environment, as for bench/hoi.py)

RERUN = ("optimize", "to-mesh", "evaluate")
# variant -> (init-object --relation, optimize --relation)
VARIANTS = {"off": ("off", "off"), "init": ("auto", "off"), "auto": ("auto", "auto")}


def scale_object_depth(ws: Path, factor: float) -> None:
    """Scale object/pose.json's t and s by ``factor`` (about the camera centre: same image)."""
    from stages.object.pose import load_object_pose, save_object_pose

    R, t, s = load_object_pose(ws / "object" / "pose.json")
    save_object_pose(ws / "object" / "pose.json", R, factor * t, factor * s, source=f"depth x{factor:g} (bench)")


def run_variant(base_ws: Path, dst: Path, gt: Path, variant: str, factor: float, steps: int | None) -> dict:
    """Copy ``base_ws``; with the init cue off rerun init-object without it; scale the object depth; rerun
    optimize / to-mesh / evaluate with the variant's ``--relation``; the scores + what ran."""
    from stages.synth.metrics import score_final_state
    from tehor_cli.manifest import Manifest
    from tehor_cli.pipeline import get_stage, replay_params, with_overrides
    from tehor_cli.runner import run_stage

    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(base_ws, dst, symlinks=True)
    init_relation, relation = VARIANTS[variant]
    if init_relation != "auto":
        stage = get_stage("init-object")
        run_stage(stage, dst, with_overrides(replay_params(stage, Manifest(dst)), relation=init_relation), force=True)
    if factor != 1.0:
        scale_object_depth(dst, factor)
    for name in RERUN:
        stage = get_stage(name)
        params = replay_params(stage, Manifest(dst))
        if name == "optimize":
            params = with_overrides(params, relation=relation, steps=steps)
        run_stage(stage, dst, params, force=True)
    info = json.loads((dst / "optimize" / "info.json").read_text())
    return {"metrics": score_final_state(dst, gt), "relations": [r["relation"] for r in info.get("relations", [])],
            "left_to_contact": info.get("relations_left_to_contact", [])}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--steps", type=int, default=80, help="optimize steps")
    ap.add_argument("--factors", type=float, nargs="+", default=[1.0, 0.75, 1.3], help="object depth factors")
    ap.add_argument("--work", type=Path, default=ROOT / ".cache" / "bench_hoi", help="bench/hoi.py's workspaces")
    ap.add_argument("--docs", type=Path, default=ROOT / "docs")
    args = ap.parse_args()

    from stages.synth.recipes import CONTACT
    from stages.synth.scene import generate_scene, write_scene
    from tehor_cli.commands.demo import run_pipeline_on_scene

    t0 = time.perf_counter()
    rows = []
    for i, (scenario, seed) in enumerate(scene_list(args.scenes)):
        folder = args.work / f"{i:02d}-{scenario}-s{seed}"
        group = "contact" if scenario in CONTACT else "non-contact"
        if not (folder / "ws" / "object" / "pose.json").is_file():
            print(f"[{i + 1}/{args.scenes}] {scenario} seed {seed}: running the pipeline first", flush=True)
            write_scene(generate_scene(scenario, seed=seed, size=args.size), folder / "scene")
            run_pipeline_on_scene(folder / "scene", folder / "ws", optimize_steps=args.steps)
        factors = args.factors if group == "non-contact" else [1.0]
        for f in factors:
            row = {"scene": folder.name, "group": group, "factor": f}
            for variant in VARIANTS if group == "non-contact" else ("off", "auto"):
                print(f"[{i + 1}/{args.scenes}] {scenario} seed {seed}: depth x{f:g}, {variant}", flush=True)
                dst = args.work / "relation_prior" / folder.name / f"x{f:g}-{variant}"
                row[variant] = run_variant(folder / "ws", dst, folder / "scene" / "gt", variant, f, args.steps)
            rows.append(row)
    summary = summarize(rows)
    meta = {"scenes": args.scenes, "size": args.size, "steps": args.steps, "factors": args.factors,
            "date": time.strftime("%Y-%m-%d %H:%M"), "total_s": round(time.perf_counter() - t0, 1),
            "machine": f"{os.cpu_count()} CPU cores"}
    args.docs.mkdir(parents=True, exist_ok=True)
    (args.docs / "relation_prior.json").write_text(json.dumps({"meta": meta, "summary": summary, "rows": rows},
                                                              indent=2, default=float) + "\n")
    md = markdown(summary, rows, meta)
    (args.docs / "relation_prior.md").write_text(md)
    print(md)
    return 0


def _cd(row: dict, variant: str) -> float | None:
    return row[variant]["metrics"]["cd_object_cm"] if row.get(variant) else None


def summarize(rows: list[dict]) -> list[dict]:
    """Per (group, factor): mean CD_object (cm) of each variant (None where it did not run), the ratios
    auto / off (``ratio``: the whole prior) and auto / init (``ratio_loss``: L_relation alone)."""
    out = []
    for key in sorted({(r["group"], r["factor"]) for r in rows}, key=lambda k: (k[0], k[1] != 1.0, k[1])):
        sel = [r for r in rows if (r["group"], r["factor"]) == key]
        mean = {v: (statistics.fmean(_cd(r, v) for r in sel) if all(r.get(v) for r in sel) else None) for v in VARIANTS}
        out.append({"group": key[0], "factor": key[1], "n": len(sel), **mean, "ratio": mean["auto"] / mean["off"],
                    "ratio_loss": mean["auto"] / mean["init"] if mean["init"] else None})
    return out


def markdown(summary: list[dict], rows: list[dict], meta: dict) -> str:
    lines = ["# Relation prior on the synthetic HOI benchmark (`bench/relation_prior.py`)", "",
             f"{meta['scenes']} scenes of `bench/hoi.py`, {meta['size']}², {meta['steps']} optimize steps, generated "
             f"{meta['date']} in {meta['total_s'] / 60:.1f} min on {meta['machine']}. Mean CD_object (cm, root-aligned, "
             "after to-mesh). *off*: the caption's relations used nowhere (`init-object --relation off`, "
             "`optimize --relation off`); *init*: init-object's near-relation depth cue only; *auto*: that and "
             "L_relation (the defaults). *depth ×f*: the init object's t and s scaled by f about the camera "
             "(same image, wrong depth).", "",
             "| scenes | depth ×f | n | off | init | auto | auto / off | auto / init |", "|---|---|---|---|---|---|---|---|"]
    f2 = lambda v: "—" if v is None else f"{v:.2f}"  # noqa: E731
    for s in summary:
        lines.append(f"| {s['group']} | {s['factor']:g} | {s['n']} | {f2(s['off'])} | {f2(s['init'])} | {f2(s['auto'])} | "
                     f"{s['ratio']:.2f} | {f2(s['ratio_loss'])} |")
    lines += ["", "Per scene (CD_object cm; relations applied by L_relation):", "",
              "| scene | depth ×f | off | init | auto | relations | left to L_contact |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scene']} | {r['factor']:g} | {f2(_cd(r, 'off'))} | {f2(_cd(r, 'init'))} | {f2(_cd(r, 'auto'))} | "
                     f"{', '.join(r['auto']['relations']) or '—'} | {', '.join(r['auto']['left_to_contact']) or '—'} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
