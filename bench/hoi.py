"""Synthetic HOI benchmark (issue 7): the whole pipeline on seeded scenes with ground truth.

For every scene (``stages.synth``): generate, run caption / init-human / init-object / inpaint-bg /
optimize / to-mesh / evaluate (``tehor_cli.commands.demo.run_pipeline_on_scene``), score the
initial state (before optimize) and the final meshes with the same root-aligned metrics
(``stages.synth.metrics``), and time every stage.  Writes a Table-1-style summary by contact /
non-contact scenes:

    docs/results.json            every scene's metrics and timings + the summary + the checks
    docs/results.md              the tables (Markdown)
    docs/images/hoi_example.png  input | before | after | turntable frame (the first contact scene)

The issue's checks are evaluated and printed (PASS/FAIL); the exit code is 0 either way (a
benchmark reports, it does not gate).  Under them, a diagnostic: every final object at its best
image-preserving depth against the body as predicted (``stages.synth.metrics.best_object_depth``),
the floor of the CD_object check for that body.

``--optimize-seeds N`` (default 3): optimize (and to-mesh) run N times per scene, with ``--seed 0 .. N-1``
(seed 0 in the scene's workspace ``ws``, the others in copies ``ws-seed<k>`` that share its init), and each
scene's *after* is the mean over the seeds.  Without SDS the seed only draws the collision SDFs' surface
samples, yet the contact scenes' trajectories are chaotic at that level: one seed's contact means move by
about ±0.25 cm (docs/departures.md, "How much the benchmark's means move").  The per-seed group means are
reported beside the mean.

``--body gt`` (the oracle-body run): init-human imports each scene's ground-truth body
(``--body-params gt/body.npz``) instead of fitting it; everything else is the same.  It separates
what init-object / optimize / to-mesh do from the error of the monocular body fit and writes
``docs/results_gt_body.{json,md}`` (no picture), workspaces under ``.cache/bench_hoi_gt_body``.

    .venv/bin/python bench/hoi.py                      # 15 scenes (all scenarios; contact ones twice), 512²
    .venv/bin/python bench/hoi.py --size 256 --steps 100 --scenes 12
    .venv/bin/python bench/hoi.py --size 256 --steps 80 --scenes 12 --body gt
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
for var, sub in {"ANNY_CACHE_DIR": "anny", "WARP_CACHE_PATH": "warp", "HF_HOME": "hf", "MPLCONFIGDIR": "mpl",
                 "TEHOR_CACHE_DIR": "tehor"}.items():
    os.environ.setdefault(var, str(ROOT / ".cache" / sub))
os.environ.setdefault("HF_HUB_OFFLINE", "1")

METRIC_KEYS = ("cd_human_cm", "cd_object_cm", "contact_f1", "collision_pct")
LABELS = {"cd_human_cm": "CD_human ↓", "cd_object_cm": "CD_object ↓", "contact_f1": "Contact ↑",
          "collision_pct": "Collision (%) ↓"}


def scene_list(n: int, first_seed: int = 0) -> list[tuple[str, int]]:
    """(scenario, seed) pairs: every scenario with seed ``first_seed``, then contact scenarios with the next
    seeds (round robin; every second round all scenarios)."""
    from stages.synth.recipes import CONTACT, NON_CONTACT

    order = [(s, first_seed) for s in CONTACT + NON_CONTACT]
    seed = first_seed + 1
    while len(order) < n:
        for s in CONTACT + NON_CONTACT if (seed - first_seed) % 2 == 0 else CONTACT:
            order.append((s, seed))
        seed += 1
    return order[:n]


def run_name(body: str, first_seed: int) -> str:
    """The stem of a run's docs (``results``, ``results_gt_body``, ``results_from_seed2``, ...) and of its
    workspace folder under .cache (``bench_hoi``, ``bench_hoi_gt_body``, ``bench_hoi_from_seed2``, ...)."""
    return ("_gt_body" if body == "gt" else "") + (f"_from_seed{first_seed}" if first_seed else "")


def _mean(values):
    vals = [v for v in values if v is not None]
    return statistics.fmean(vals) if vals else None


def mean_metrics(runs: list[dict]) -> dict:
    """The per-key mean of several metric dicts: numbers averaged (None where no run has one), any other value
    (the alignment's description) taken from the first run."""
    keys = list(dict.fromkeys(k for m in runs for k in m))

    def number(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool)

    return {k: _mean(m.get(k) for m in runs) if any(number(m.get(k)) for m in runs) else runs[0].get(k) for k in keys}


def summarize(rows: list[dict]) -> dict:
    """Per group (contact / non-contact): mean of each metric before and after, and counts; with several
    optimize seeds also each seed's group means (``after_by_seed``, seeds every row of the group has)."""
    out = {}
    for group in ("contact", "non-contact"):
        sel = [r for r in rows if r["group"] == group and r.get("after") and r.get("before")]
        seeds = sorted(set.intersection(*(set(r["after_by_seed"]) for r in sel)), key=int) \
            if sel and all(r.get("after_by_seed") for r in sel) else []
        out[group] = {
            "n": len(sel),
            "before": {k: _mean(r["before"].get(k) for r in sel) for k in METRIC_KEYS},
            "after": {k: _mean(r["after"].get(k) for r in sel) for k in METRIC_KEYS},
            "after_best_depth": {"cd_object_cm": _mean((r.get("after_best_depth") or {}).get("cd_object_cm")
                                                       for r in sel)},
            "after_by_seed": {sd: {k: _mean(r["after_by_seed"][sd].get(k) for r in sel) for k in METRIC_KEYS}
                              for sd in seeds},
        }
    return out


def checks(summary: dict) -> list[tuple[str, bool | None, str]]:
    """The issue's acceptance checks on the summary: (description, passed (None: no data), "value vs threshold")."""
    c, n = summary["contact"], summary["non-contact"]
    res = []

    def add(desc, a, b, ok):
        if a is None or b is None:
            res.append((desc, None, "no data"))
        else:
            res.append((desc, bool(ok(a, b)), f"{a:.4f} vs {b:.4f}"))

    before_cd = c["before"]["cd_object_cm"]
    add("contact: CD_object after <= 0.6 x before", c["after"]["cd_object_cm"],
        None if before_cd is None else 0.6 * before_cd, lambda a, b: a <= b)
    add("contact: Contact F1 after >= 0.5", c["after"]["contact_f1"], 0.5, lambda a, b: a >= b)
    before_f1 = c["before"]["contact_f1"]
    add("contact: Contact F1 after >= before + 0.15", c["after"]["contact_f1"],
        None if before_f1 is None else before_f1 + 0.15, lambda a, b: a >= b)
    add("contact: collision after <= 1 %", c["after"]["collision_pct"], 1.0, lambda a, b: a <= b)
    add("non-contact: CD_object after <= before", n["after"]["cd_object_cm"], n["before"]["cd_object_cm"],
        lambda a, b: a <= b)
    return res


def _fmt(v) -> str:
    return "—" if v is None else f"{v:.3f}"


def best_depth_paragraph(summary: dict) -> str:
    """The diagnostic under the checks: how low CD_object gets with the body as predicted (best_object_depth)."""
    parts = []
    for group in ("contact", "non-contact"):
        s = summary[group]
        best, before = s["after_best_depth"]["cd_object_cm"], s["before"]["cd_object_cm"]
        if best is not None and before:
            parts.append(f"{group} {_fmt(s['after']['cd_object_cm'])} → {_fmt(best)} cm ({best / before:.3f} × before)")
    if not parts:
        return ""
    return ("Diagnostic, not a paper metric — *best depth*: each final object slid along its viewing rays (scaled "
            "about the camera, its image unchanged) to the depth with the lowest CD_object, the human as predicted "
            "(`stages.synth.metrics.best_object_depth`, ±20 %). No placement of the object that agrees with the "
            "image does better against this body, so it is the floor of the CD_object check for it: "
            + "; ".join(parts) + ".")


def scene_seconds(row: dict) -> float:
    """A scene's wall time: its pipeline run plus the other optimize seeds' optimize + to-mesh."""
    return sum(row.get("seconds", {}).values()) + sum(sum(v.values()) for v in row.get("seconds_other_seeds", {}).values())


def seed_table(summary: dict) -> list[str]:
    """Markdown lines: each optimize seed's group means after optimize, and their mean (what the checks use)."""
    c, n = summary["contact"], summary["non-contact"]
    seeds = list(c.get("after_by_seed") or {})
    if len(seeds) < 2:
        return []
    lines = ["", f"*After optim.* is the mean over {len(seeds)} optimize seeds (`--optimize-seeds`); per seed:", "",
             "| optimize seed | contact CD_object ↓ | contact Contact ↑ (gain) | contact Collision (%) ↓ "
             "| non-contact CD_object ↓ |", "|---|---|---|---|---|"]
    f1_before = c["before"]["contact_f1"]

    def row(name, ca, na):
        gain = "" if ca.get("contact_f1") is None or f1_before is None else f" ({ca['contact_f1'] - f1_before:+.4f})"
        return (f"| {name} | {_fmt(ca.get('cd_object_cm'))} | {_fmt(ca.get('contact_f1'))}{gain} | "
                f"{_fmt(ca.get('collision_pct'))} | {_fmt(na.get('cd_object_cm'))} |")

    for sd in seeds:
        lines.append(row(sd, c["after_by_seed"][sd], (n.get("after_by_seed") or {}).get(sd, {})))
    lines.append(row("**mean**", c["after"], n["after"]))
    return lines


def skipped_note(rows: list[dict]) -> str:
    """A sentence when some stage runs were up to date and skipped (their times are the recorded ones)."""
    n = sum(len(r.get("skipped", [])) for r in rows)
    if not n:
        return ""
    total = sum(len(r.get("seconds", {})) + sum(len(v) for v in r.get("seconds_other_seeds", {}).values()) for r in rows)
    return (f" {n} of {total} stage runs were up to date and skipped; their times below are those recorded when "
            "they ran, so the run itself took less than their sum.")


def markdown(summary: dict, rows: list[dict], chk, meta: dict) -> str:
    lines = [
        "# Synthetic HOI benchmark (`make bench-hoi`)" + (", ground-truth body" if meta.get("body") == "gt" else "")
        + (f", held-out scenes (seeds from {meta['first_seed']})" if meta.get("first_seed") else ""),
        "",
        f"{meta['n_scenes']} seeded synthetic scenes (`stages.synth`), {meta['size']}² images, embedded (offline, CPU) "
        f"backends, optimize steps: {meta['steps'] or 'stage default'}, optimize seeds per scene: "
        f"{meta.get('optimize_seeds', 1)}; generated {meta['date']} in "
        f"{meta['total_s'] / 60:.1f} min on {meta['machine']}." + skipped_note(rows),
        "Metrics as in the paper (section 4.2), root-aligned: CD in cm (sum of both directed mean distances, "
        "10k surface samples), Contact = F1 of human vertices within 5 cm of the object, Collision = % of "
        "human vertices inside the object.  *Before optim.* is the state the init stages produce "
        + ("(**the ground-truth body**, imported by init-human, + weight-free object pose search): the oracle-body "
           "run, which leaves out the error of the monocular body fit." if meta.get("body") == "gt" else
           "(keypoint fit + weight-free object pose search)."),
        f"Stage settings changed from their defaults: {meta.get('stage_overrides') or 'none'}"
        + ("" if meta.get("complete", True) else "  **(partial run: not every scene has finished)**"),
        "",
        "| Scenes | | " + " | ".join(LABELS[k] for k in METRIC_KEYS) + " |",
        "|---|---|" + "---|" * len(METRIC_KEYS),
    ]
    for group in ("contact", "non-contact"):
        s = summary[group]
        for col, name in (("before", "Before optim."), ("after", "After optim.")):
            vals = [s[col][k] if not (group == "non-contact" and k == "contact_f1") else None for k in METRIC_KEYS]
            lines.append(f"| {group} (n={s['n']}) | {name} | " + " | ".join(_fmt(v) for v in vals) + " |")
    lines += ["", "Checks (issue 7):", ""]
    for desc, ok, vals in chk:
        mark = "n/a" if ok is None else ("PASS" if ok else "FAIL")
        lines.append(f"- {mark}: {desc} ({vals})")
    lines += seed_table(summary)
    lines += ["", best_depth_paragraph(summary)]
    if meta.get("body") != "gt":
        lines += ["", body_distance_paragraph(rows)]
    lines += ["", "Per scene:", "", "| scene | seed | object | " + " | ".join(
        f"{LABELS[k]} before → after" for k in METRIC_KEYS) + " | CD_object after, per optimize seed "
        "| CD_object, best depth (k) | body distance, pred / GT | time (s) |",
        "|---|---|---|" + "---|" * (len(METRIC_KEYS) + 4)]
    for r in rows:
        cells = []
        for k in METRIC_KEYS:
            b = (r.get("before") or {}).get(k)
            a = (r.get("after") or {}).get(k)
            cells.append(f"{_fmt(b)} → {_fmt(a)}")
        by_seed = r.get("after_by_seed") or {}
        cells.append(" / ".join(_fmt(m.get("cd_object_cm")) for m in by_seed.values()) or "—")
        bd = r.get("after_best_depth") or {}
        cells.append(f"{_fmt(bd.get('cd_object_cm'))} ({bd['k']:.3f})" if bd else "—")
        k = (r.get("body_distance_ratio") or {}).get("before")
        cells.append("—" if k is None else f"{k:.3f}")
        err = f" ({r['error']})" if r.get("error") else ""
        lines.append(f"| {r['scenario']}{err} | {r['seed']} | {r.get('object', '')} | " + " | ".join(cells)
                     + f" | {scene_seconds(r):.0f} |")
    stage_names = sorted({k for r in rows for k in r.get("seconds", {})}, key=lambda k: list(rows[0]["seconds"]).index(k)
                         if k in rows[0].get("seconds", {}) else 99)
    lines += ["", "Median time per stage (s):", "", "| " + " | ".join(stage_names) + " |",
              "|" + "---|" * len(stage_names),
              "| " + " | ".join(f"{statistics.median([r['seconds'][k] for r in rows if k in r.get('seconds', {})]):.1f}"
                                for k in stage_names) + " |"]
    if meta.get("body") != "gt" and not meta.get("first_seed"):
        lines += ["", "![input | before | after | turntable frame](images/hoi_example.png)"]
    lines += [""]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=15, help="number of scenes (>= 12 for the report)")
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--steps", type=int, default=None, help="optimize steps (default: the stage's default)")
    ap.add_argument("--body", choices=("fit", "gt"), default="fit",
                    help="fit: init-human fits the body (the pipeline); gt: it imports the scene's ground-truth body")
    ap.add_argument("--work", type=Path, default=None,
                    help="scenes and workspaces (default .cache/bench_hoi, .cache/bench_hoi_gt_body with --body gt, "
                         "..._from_seed<K> with --first-seed K)")
    ap.add_argument("--docs", type=Path, default=ROOT / "docs", help="where results.{json,md} and images/ go")
    ap.add_argument("--force", action="store_true", help="rerun every stage")
    ap.add_argument("--fit-starts", type=int, default=None, help="init-human multi-start count (default: the stage's)")
    ap.add_argument("--fit-steps", type=int, default=None, help="init-human final fit steps (default: the stage's)")
    ap.add_argument("--first-seed", type=int, default=0,
                    help="scene seeds start here: 0 is the benchmark; another value gives a held-out set of scenes "
                         "(docs/results_from_seed<K>.*) to check that a change found on the benchmark carries over")
    ap.add_argument("--optimize-seeds", type=int, default=3,
                    help="optimize + to-mesh runs per scene (seeds 0..N-1); a scene's *after* is their mean")
    args = ap.parse_args()
    if args.optimize_seeds < 1 or args.first_seed < 0:
        print("error: --optimize-seeds must be >= 1 and --first-seed >= 0", file=sys.stderr)
        return 2
    if args.work is None:
        args.work = ROOT / ".cache" / f"bench_hoi{run_name(args.body, args.first_seed)}"
    extra = {"init-human": {k: v for k, v in (("starts", args.fit_starts), ("steps", args.fit_steps)) if v is not None}}

    from stages.synth.metrics import score_final_state
    from stages.synth.recipes import CONTACT
    from stages.synth.scene import generate_scene, write_scene
    from tehor_cli.commands.demo import run_pipeline_on_scene

    rows: list[dict] = []
    t_all = time.perf_counter()
    picture_done = False
    for i, (scenario, seed) in enumerate(scene_list(args.scenes, args.first_seed)):
        folder = args.work / f"{i:02d}-{scenario}-s{seed}"
        print(f"[{i + 1}/{args.scenes}] {scenario} seed {seed}", flush=True)
        row: dict = {"scenario": scenario, "seed": seed}
        try:
            t = time.perf_counter()
            scene = generate_scene(scenario, seed=seed, size=args.size)
            write_scene(scene, folder / "scene")
            row |= {"group": "contact" if scene.info["contact_scenario"] else "non-contact",
                    "object": scene.info["object_word"], "seconds": {"generate": time.perf_counter() - t}}
            run = run_pipeline_on_scene(folder / "scene", folder / "ws", optimize_steps=args.steps, force=args.force,
                                        extra=scene_extra(extra, folder / "scene", args.body))
            row["seconds"] |= run.seconds
            row["skipped"] = list(run.skipped)
            row["before"] = run.before
            row["body_distance_ratio"] = body_distance_ratios(folder / "ws")
            if run.after:
                after, best = {"0": run.after}, {"0": after_best_depth(folder / "ws")}
                for sd in range(1, args.optimize_seeds):
                    ws_sd, secs, skipped = seed_workspace(folder, sd, force=args.force)
                    row["skipped"] += [f"{name} (seed {sd})" for name in skipped]
                    after[str(sd)], best[str(sd)] = score_final_state(ws_sd, folder / "scene" / "gt"), after_best_depth(ws_sd)
                    row.setdefault("seconds_other_seeds", {})[str(sd)] = secs
                row["after"], row["after_by_seed"] = mean_metrics(list(after.values())), after
                row["after_best_depth"] = {**mean_metrics(list(best.values())), "by_seed": best}
            if args.body == "fit" and not args.first_seed and not picture_done and row["group"] == "contact" and run.before and run.after:
                write_picture(folder, scene, args.docs / "images" / "hoi_example.png")
                picture_done = True
        except Exception as e:  # keep benchmarking the other scenes; the row records the failure
            row.setdefault("group", "contact" if scenario in CONTACT else "non-contact")
            row["error"] = f"{type(e).__name__}: {e}"
            print(f"  failed: {row['error']}", flush=True)
        rows.append(row)
        report(rows, args, time.perf_counter() - t_all, extra, final=i + 1 == args.scenes)
    return 0


def after_best_depth(ws: Path) -> dict:
    """``best_object_depth`` of a scene workspace's final state (``{"cd_object_cm", "k"}``); the scene's
    ground truth is ``ws/../scene/gt``."""
    from stages.synth.metrics import best_object_depth, final_state

    human, obj, root = final_state(ws)
    return best_object_depth(human, obj, ws.parent / "scene" / "gt", pred_root=root)


def body_distance_ratios(ws: Path) -> dict:
    """``{"before", "after"}``: ``body_distance_ratio`` of init-human's and optimize's body (None where the
    stage has no body.npz); the scene's ground truth is ``ws/../scene/gt``."""
    from stages.synth.metrics import body_distance_ratio, body_mesh

    out = {}
    for key, rel in (("before", "human/body.npz"), ("after", "optimize/body.npz")):
        out[key] = body_distance_ratio(body_mesh(ws / rel)[1], ws.parent / "scene" / "gt") if (ws / rel).is_file() else None
    return out


def body_distance_paragraph(rows: list[dict]) -> str:
    """The diagnostic of the body's scale: how far each fitted body's distance is from the GT's (one image
    cannot tell a body from a larger, farther one)."""
    ks = [r["body_distance_ratio"]["before"] for r in rows if (r.get("body_distance_ratio") or {}).get("before")]
    if not ks:
        return ""
    dev = sorted(abs(k - 1.0) for k in ks)
    return ("Diagnostic — *body distance*: the predicted pelvis's distance from the camera over the GT's "
            f"(`stages.synth.metrics.body_distance_ratio`, before optimize): {min(ks):.3f}–{max(ks):.3f}, "
            f"median |k − 1| {100 * statistics.median(dev):.1f} %. The fit gives every body about Anny's average adult "
            "size, and one image cannot tell a body from one k times as large and k times as far. Root-aligned, an "
            "object placed right in the camera frame is then off, relative to the body, by (k − 1) × the body's "
            "distance; one placed right relative to the body is k times too large.")


def _upstream_outputs(ws: Path) -> dict:
    """The manifest's outputs of every stage before optimize (what the seed copies share)."""
    from tehor_cli.pipeline import stage_names

    names = stage_names()
    stages = json.loads((ws / "manifest.json").read_text()).get("stages", {}) if (ws / "manifest.json").is_file() else {}
    return {name: (stages.get(name) or {}).get("outputs") for name in names[:names.index("optimize")]}


def seed_workspace(folder: Path, seed: int, force: bool = False) -> tuple[Path, dict, list[str]]:
    """Run optimize ``--seed seed`` + to-mesh in ``folder/ws-seed<seed>``, a copy of ``folder/ws``'s init
    (every output of the stages before optimize; optimize's other params as the pipeline ran them).  The
    copy is made again when ``ws``'s init changed or ``force``; otherwise the runner skips what is up to date.
    Returns (workspace, seconds per stage, the stages that were up to date); a skipped stage's seconds are
    those its manifest recorded (``tehor_cli.commands.demo.timed_run``)."""
    import shutil

    from tehor_cli.commands.demo import timed_run
    from tehor_cli.manifest import Manifest
    from tehor_cli.pipeline import get_stage, replay_params, with_overrides

    src, dst = folder / "ws", folder / f"ws-seed{seed}"
    if force or not dst.is_dir() or _upstream_outputs(src) != _upstream_outputs(dst):
        if dst.exists():
            shutil.rmtree(dst)
        shutil.copytree(src, dst, ignore=shutil.ignore_patterns(".tehor.lock", ".tmp-*", "optimize", "mesh",
                                                                "eval.json", "demo_metrics.json"))
    seconds, skipped = {}, []
    for name in ("optimize", "to-mesh"):
        stage = get_stage(name)
        params = replay_params(stage, Manifest(src))
        if name == "optimize":
            params = with_overrides(params, seed=seed)
        seconds[name], ran = timed_run(stage, dst, params, force=force)
        if not ran:
            skipped.append(name)
    return dst, seconds, skipped


def scene_extra(extra: dict, scene_dir: Path, body: str) -> dict:
    """The stage overrides for one scene: ``--body gt`` makes init-human import ``gt/body.npz``."""
    from tehor_cli.commands.demo import with_gt_body

    return with_gt_body(extra, scene_dir) if body == "gt" else extra


def report(rows: list[dict], args, total_s: float, extra: dict, final: bool) -> None:
    """Write docs/results[_gt_body].{json,md} for the rows so far (after every scene, so a stopped run keeps its results)."""
    summary = summarize(rows)
    chk = checks(summary)
    meta = {"n_scenes": len(rows), "size": args.size, "steps": args.steps, "date": time.strftime("%Y-%m-%d %H:%M"),
            "total_s": total_s, "machine": f"{os.cpu_count()} CPU cores (shared)", "stage_overrides": extra,
            "body": args.body, "complete": final,
            "optimize_seeds": args.optimize_seeds, "first_seed": args.first_seed}
    stem = "results" + run_name(args.body, args.first_seed)
    args.docs.mkdir(parents=True, exist_ok=True)
    (args.docs / f"{stem}.json").write_text(json.dumps(
        {"meta": meta, "summary": summary, "checks": [{"check": d, "passed": ok, "values": v} for d, ok, v in chk],
         "scenes": rows}, indent=2, default=float) + "\n")
    md = markdown(summary, rows, chk, meta)
    (args.docs / f"{stem}.md").write_text(md)
    if final:
        print(md)


def write_picture(folder: Path, scene, path: Path) -> None:
    """input | before | after | turntable frame for one benchmark scene."""
    from stages.core.imageio import write_rgb
    from stages.synth.metrics import _canonical_object, _mesh, body_mesh, object_mesh_from_pose
    from stages.synth.pictures import comparison_strip

    ws = folder / "ws"
    human0, _ = body_mesh(ws / "human" / "body.npz")
    obj0 = object_mesh_from_pose(_canonical_object(ws, folder / "scene" / "object_template.obj"), ws / "object" / "pose.json")
    after = (_mesh(ws / "mesh" / "human_mesh.obj"), _mesh(ws / "mesh" / "object_mesh.obj"))
    strip = comparison_strip(scene.image, scene.camera, (human0, obj0), after)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_rgb(path, strip)


if __name__ == "__main__":
    sys.exit(main())
