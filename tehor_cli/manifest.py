"""``manifest.json``: one record per stage (backend, params by value, input/output hashes, versions,
command line, times, status), cache keys and the "up to date / stale because …" decision."""

from __future__ import annotations

import dataclasses
import json
import os
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from stages.base import Stage, UsageError
from tehor_cli.hashing import file_sha256, json_sha256

MANIFEST = "manifest.json"
FORMAT_VERSION = 1


# ---- params <-> JSON ------------------------------------------------------------------------
def params_to_dict(params: Any) -> dict[str, Any]:
    """A params dataclass by value (paths as strings, tuples as lists)."""
    out = {}
    for f in dataclasses.fields(params):
        v = getattr(params, f.name)
        if isinstance(v, Path):
            v = str(v)
        elif isinstance(v, tuple):
            v = list(v)
        out[f.name] = v
    return out


def params_from_dict(cls: type, data: dict[str, Any]) -> Any:
    """Rebuild a params dataclass from :func:`params_to_dict` output (unknown keys ignored)."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        v = data[f.name]
        hint = str(hints.get(f.name, ""))
        if v is not None and "Path" in hint:
            v = Path(v)
        elif isinstance(v, list) and "tuple" in hint:
            v = tuple(v)
        kwargs[f.name] = v
    return cls(**kwargs)


def file_params(params: Any) -> dict[str, Path]:
    """Params fields marked ``metadata=FILE`` that are set: name -> path."""
    out = {}
    for f in dataclasses.fields(params):
        if f.metadata.get("file"):
            v = getattr(params, f.name)
            if v is None or v == "":
                continue
            for i, p in enumerate(v if isinstance(v, (list, tuple)) else [v]):
                out[f.name if not isinstance(v, (list, tuple)) else f"{f.name}[{i}]"] = Path(p)
    return out


# ---- the manifest file ----------------------------------------------------------------------
class Manifest:
    """The workspace's manifest.  ``stages[name]`` is the last successful record of that stage;
    ``failures[name]`` the last failed run (cleared by the next success)."""

    def __init__(self, ws: Path):
        self.ws = Path(ws)
        self.path = self.ws / MANIFEST
        self.data: dict[str, Any] = {"format_version": FORMAT_VERSION, "stages": {}, "failures": {}}
        if self.path.exists():
            try:
                self.data = json.loads(self.path.read_text())
            except (ValueError, UnicodeDecodeError) as e:
                raise UsageError(f"{self.path} is corrupt ({e}); delete it to rebuild the workspace records")
            self.data.setdefault("stages", {})
            self.data.setdefault("failures", {})

    @property
    def stages(self) -> dict[str, dict]:
        return self.data["stages"]

    @property
    def failures(self) -> dict[str, dict]:
        return self.data["failures"]

    def record(self, name: str) -> dict | None:
        return self.stages.get(name)

    def save(self) -> None:
        """Atomic write (temporary file + rename)."""
        tmp = self.path.with_name(f".{MANIFEST}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(self.data, indent=2, sort_keys=False, default=str) + "\n")
        os.replace(tmp, self.path)

    def producer(self, rel: str, sha: str) -> str:
        """Which stage's recorded output this file is (by hash), else 'outside'."""
        for name, rec in self.stages.items():
            if rec.get("outputs", {}).get(rel) == sha:
                return name
        return "outside"


# ---- the cache decision ---------------------------------------------------------------------
@dataclass
class Plan:
    """What the runner will do for one stage: the cache key and whether/why it must run."""

    stage: str
    key: str
    backend: str
    params: dict[str, Any]
    inputs: dict[str, dict[str, str]]  # rel -> {"sha256", "from"}
    up_to_date: bool
    reasons: list[str]

    def describe(self) -> str:
        if self.up_to_date:
            return f"{self.stage}: up to date, skipped (key {self.key[:10]})"
        return f"{self.stage}: will run — " + "; ".join(self.reasons)


def gather_inputs(stage: Stage, ws: Path, params: Any, manifest: Manifest) -> dict[str, dict[str, str]]:
    """Hashes of every input the stage will read: required, optional-present, dynamic and file params.

    A missing required input is *not* an error here (the stage raises MissingInput with the producer).
    """
    rels = list(stage.inputs) + [r for r in stage.optional_inputs if (ws / r).is_file()]
    if stage.dynamic_inputs is not None:
        rels += [r for r in stage.dynamic_inputs(params, ws) if r not in rels]
    found: dict[str, dict[str, str]] = {}
    for rel in rels:
        p = ws / rel
        if p.is_file():
            sha = file_sha256(p)
            found[rel] = {"sha256": sha, "from": manifest.producer(rel, sha)}
    for name, path in file_params(params).items():
        if not path.is_file():
            raise UsageError(f"--{name.split('[')[0].replace('_', '-')}: no such file {path}")
        found[f"param:{name}"] = {"sha256": file_sha256(path), "from": "outside", "path": str(path)}
    return found


def cache_key(stage: Stage, backend: str, params: dict, inputs: dict) -> str:
    """Hash of what a stage's outputs depend on.  Unset (None) params are left out, so a new optional
    parameter does not make every existing workspace's record stale."""
    return json_sha256(
        {
            "stage": stage.name,
            "version": stage.version,
            "backend": backend,
            "params": {k: v for k, v in params.items() if v is not None},
            "inputs": {k: v["sha256"] for k, v in sorted(inputs.items())},
        }
    )


def plan_stage(stage: Stage, ws: Path, params: Any, manifest: Manifest, force: bool = False) -> Plan:
    backend = stage.backend_for(params, ws)
    pdict = params_to_dict(params)
    inputs = gather_inputs(stage, ws, params, manifest)
    key = cache_key(stage, backend, pdict, inputs)
    rec = manifest.record(stage.name)
    reasons: list[str] = []
    if force:
        reasons.append("--force")
    if rec is None:
        reasons.append("never ran")
    else:
        if rec.get("version") != stage.version:
            reasons.append(f"stage version {rec.get('version')} -> {stage.version}")
        if rec.get("backend") != backend:
            reasons.append(f"backend {rec.get('backend')} -> {backend}")
        old = rec.get("params", {})
        changed = sorted(k for k in set(old) | set(pdict) if old.get(k) != pdict.get(k))
        if changed:
            reasons.append("params changed: " + ", ".join(changed))
        old_in = {k: v.get("sha256") for k, v in rec.get("inputs", {}).items()}
        new_in = {k: v["sha256"] for k, v in inputs.items()}
        changed_in = sorted(k for k in set(old_in) | set(new_in) if old_in.get(k) != new_in.get(k))
        if changed_in:
            reasons.append("inputs changed: " + ", ".join(changed_in))
        if not reasons and rec.get("key") != key:
            reasons.append("cache key changed")
        for rel, sha in rec.get("outputs", {}).items():
            p = ws / rel
            if not p.is_file():
                reasons.append(f"output {rel} missing")
                break
            if file_sha256(p) != sha:
                reasons.append(f"output {rel} modified")
                break
    return Plan(stage.name, key, backend, pdict, inputs, up_to_date=not reasons, reasons=reasons)
