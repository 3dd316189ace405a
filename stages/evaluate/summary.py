"""Tables over many evaluated workspaces: mean / median / count per metric, grouped, failures listed.

A workspace without a readable ``eval.json`` is a failure (listed with the reason, never
dropped silently).  A metric that is null in a sample (e.g. contact F1 under the ``skip``
no-contact policy) is left out of that metric's mean and counted in ``n_null``.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

METRICS = ("cd_human_cm", "cd_object_cm", "contact_precision", "contact_recall", "contact_f1", "collision")
BY_ALIASES = {"contact": "gt_has_contact"}


@dataclass
class Summary:
    rows: list[dict]  # one per (group, metric): group, metric, mean, median, count, n_null
    groups: dict[str, list[str]]  # group -> sample names
    failures: list[tuple[str, str]]  # (workspace, reason)
    conventions: dict = field(default_factory=dict)  # convention -> set of values seen (as a sorted list)


def _lookup(d: dict, dotted: str):
    cur = d
    for part in dotted.split("."):
        if not isinstance(cur, dict) or part not in cur:
            return None
        cur = cur[part]
    return cur


def _group_name(by: str | None, value) -> str:
    if by is None:
        return "all"
    if by in ("contact", "gt_has_contact"):
        return {True: "contact", False: "non-contact"}.get(value, "unknown")
    return "unknown" if value is None else str(value)


def _failure_reason(ws: Path) -> str:
    if not ws.is_dir():
        return "not a folder"
    mpath = ws / "manifest.json"
    if mpath.is_file():
        try:
            failures = json.loads(mpath.read_text()).get("failures", {})
        except (json.JSONDecodeError, UnicodeDecodeError):
            failures = {}
        if failures:
            name, rec = next(iter(failures.items()))
            return f"{name} failed: {rec.get('error', '?')}"
    return "no eval.json (run `tehor evaluate WS --gt DIR`)"


def summarize(workspaces: list[Path], by: str | None = None, metrics: tuple[str, ...] = METRICS) -> Summary:
    """Aggregate ``WS/eval.json`` over ``workspaces``, grouped by the dotted field ``by`` (e.g.
    ``contact``, ``meta.category``, ``prediction``)."""
    key = BY_ALIASES.get(by, by) if by else None
    samples: dict[str, list[tuple[str, dict]]] = {}
    failures: list[tuple[str, str]] = []
    conventions: dict[str, set] = {}
    for ws in workspaces:
        ws = Path(ws)
        path = ws / "eval.json"
        if not path.is_file():
            failures.append((str(ws), _failure_reason(ws)))
            continue
        try:
            data = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            failures.append((str(ws), f"eval.json is not valid JSON ({e})"))
            continue
        group = _group_name(by, _lookup(data, key) if key else None)
        samples.setdefault(group, []).append((str(ws), data))
        conv = data.get("conventions", {})
        for name, value in (("alignment", _lookup(conv, "alignment.mode")), ("cd_sampling", conv.get("cd_sampling")),
                            ("no_contact_policy", _lookup(conv, "contact.no_contact_policy")),
                            ("prediction", data.get("prediction"))):
            if value is not None:
                conventions.setdefault(name, set()).add(str(value))
    rows = []
    for group in sorted(samples):
        for m in metrics:
            vals = [d.get(m) for _, d in samples[group]]
            nums = np.array([v for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool)], float)
            rows.append({
                "group": group, "metric": m,
                "mean": float(nums.mean()) if len(nums) else None,
                "median": float(np.median(nums)) if len(nums) else None,
                "count": int(len(nums)), "n_null": int(len(vals) - len(nums)),
            })
    return Summary(rows, {g: [w for w, _ in s] for g, s in samples.items()}, failures,
                   {k: sorted(v) for k, v in conventions.items()})


def write_csv(summary: Summary, path: Path) -> Path:
    """One row per (group, metric); failures appended as rows with metric ``FAILED``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["group", "metric", "mean", "median", "count", "n_null", "note"])
        for r in summary.rows:
            w.writerow([r["group"], r["metric"], "" if r["mean"] is None else f"{r['mean']:.6g}",
                        "" if r["median"] is None else f"{r['median']:.6g}", r["count"], r["n_null"], ""])
        for ws, reason in summary.failures:
            w.writerow([ws, "FAILED", "", "", 0, 0, reason])
    return path
