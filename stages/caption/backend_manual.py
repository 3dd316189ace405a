"""Typed captions: ``--object``, ``--description``, ``--contact "left hand, right hand"|none`` or ``--from FILE``.

Validated like a model's answer, but strictly: a contact phrase that is not a body part is a usage
error (the user can fix it), not something to keep and report.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from stages.base import UsageError
from stages.caption.parsing import validate_parts
from stages.caption.prompts import part_list_text
from stages.caption.two_stage import Caption

# keys accepted in --from FILE (caption.json itself is accepted, so a result can be fed back)
FILE_KEYS = {"object", "description", "holistic", "contact", "raw", "backend", "model", "prompt_version",
             "relations", "relations_unmatched", "relation_matcher"}


def load_caption_file(path: Path) -> dict[str, Any]:
    """Read a JSON or YAML caption file into a dict (one-line errors)."""
    if not path.is_file():
        raise UsageError(f"--from {path}: no such file")
    text = path.read_text(encoding="utf-8", errors="replace")
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as e:
            raise UsageError(f"--from {path}: not valid YAML ({str(e).splitlines()[0]})") from None
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise UsageError(f"--from {path}: not valid JSON ({e})") from None
    if not isinstance(data, dict):
        raise UsageError(f"--from {path}: expected a mapping with object, description, contact")
    unknown = sorted(set(data) - FILE_KEYS)
    if unknown:
        raise UsageError(f"--from {path}: unknown key(s) {', '.join(unknown)}; use object, description, contact")
    return data


def caption_from_fields(obj: Any, description: Any, contact: Any, where: str) -> Caption:
    """Validate typed fields into a :class:`Caption`; ``where`` names the flag/file in errors."""
    if not isinstance(obj, str) or not obj.strip():
        raise UsageError(f"{where}: the object is missing — give --object NAME (e.g. --object chair)")
    if not isinstance(description, str) or not description.strip():
        raise UsageError(f"{where}: the description is missing — give --description 'A man sits on a chair.'")
    obj = " ".join(obj.split()).strip(" .").lower()
    desc = " ".join(description.split())
    if desc[-1] not in ".!?":
        desc += "."
    if contact is None:
        parts, bad = [], []
    elif isinstance(contact, (str, list, tuple)):
        text = contact if isinstance(contact, str) else list(contact)
        if isinstance(text, str) and not text.strip():
            parts, bad = [], []
        else:
            try:
                parts, bad = validate_parts(text, where)
            except TypeError as e:
                raise UsageError(str(e)) from None
    else:
        raise UsageError(f"{where}: contact must be a list of body parts or a comma-separated string")
    if bad:
        raise UsageError(
            f"{where}: {', '.join(repr(b) for b in bad)} not a body part; choose from: {part_list_text()} (or none)"
        )
    return Caption(object=obj, holistic=desc, contact=parts,
                   raw={"holistic_answer": None, "contact_answer": contact if isinstance(contact, str) else None,
                        "unmapped": [], "contact_given": contact is not None})


def caption_manual(object_: str | None, description: str | None, contact: str | None,
                   from_file: Path | None) -> Caption:
    """Merge ``--from FILE`` with flags (flags win) and validate."""
    data: dict[str, Any] = {}
    where = "caption"
    if from_file is not None:
        data = load_caption_file(Path(from_file))
        where = f"--from {from_file}"
    if object_ is None and description is None and contact is None and not data:
        raise UsageError(
            "caption: nothing to caption with — give --object and --description (and --contact), "
            "--from FILE, or a model: --backend openai|hf --model ..."
        )
    obj = object_ if object_ is not None else data.get("object")
    desc = description if description is not None else data.get("description", data.get("holistic"))
    cont = contact if contact is not None else data.get("contact")
    if object_ is not None or description is not None or contact is not None:
        where = "caption flags" if from_file is None else f"{where} + flags"
    cap = caption_from_fields(obj, desc, cont, where)
    cap.raw["source"] = str(from_file) if from_file is not None else "flags"
    return cap
