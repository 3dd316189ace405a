"""Strict-but-forgiving parsing of the two VLM answers.

Forgiving where it is safe: markdown emphasis, quotes, a leading ``Output:`` (or ``Example N -
Output:``), extra lines of chatter around the one ``Output:`` line, a trailing period, synonyms
and plurals of body parts, a side word anywhere in the phrase.  Strict elsewhere: an answer with no
``object, description`` split raises :class:`MalformedAnswer`; a contact phrase that cannot be
mapped to the vocabulary (or names a side relative to the viewer) is returned as *unmapped* and
kept in ``caption.json``'s ``raw`` — never silently dropped, never guessed.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

from stages.core.body.vocabulary import PARTS, normalize_part

# A side named relative to the image/viewer cannot be mapped to the person's side without knowing
# which way they face: such phrases stay unmapped.
_VIEWER_WORDS = re.compile(r"\b(viewer|viewers|camera|image|picture|photo|our|my|screen)\b", re.I)
_SIDE_RE = re.compile(r"\b(left|right)\b", re.I)
_OUTPUT_RE = re.compile(r"(?:^|\b)output\s*[:\-]\s*", re.I)
# Answers that are refusals or chatter, not the requested format.
_REFUSAL_RE = re.compile(r"\b(sorry|i can ?not|i can't|i'm|i am|unable to|as an ai|apologi[sz]e|cannot help)\b", re.I)
_NONE_RE = re.compile(r"^\s*(none|no contact|nothing|n/?a|no)\s*[.!]?\s*$", re.I)


class MalformedAnswer(ValueError):
    """The model's answer does not follow the requested output format."""


@dataclass
class ContactParse:
    parts: list[str] = field(default_factory=list)
    unmapped: list[str] = field(default_factory=list)
    said_none: bool = False


def _clean(text: str) -> str:
    """Drop markdown emphasis/code fences and normalise whitespace, keeping line breaks."""
    t = text.replace("\r", "")
    t = re.sub(r"```[a-zA-Z]*", "", t)
    t = t.replace("**", "").replace("__", "").replace("`", "")
    return "\n".join(" ".join(line.split()) for line in t.split("\n")).strip()


_PAIRS = {'"': '"', "'": "'", "“": "”", "{": "}", "[": "]", "(": ")", "<": ">"}


def _strip_quotes(s: str) -> str:
    """Remove quotes and template braces around a value ('"chair"', '{chair}', '[left hand]')."""
    s = s.strip()
    while len(s) >= 2 and s[0] in _PAIRS and s[-1] == _PAIRS[s[0]]:
        s = s[1:-1].strip()
    return s.strip("\"'“”{}[] ").strip()


def output_line(answer: str) -> str:
    """The payload after the last ``Output:`` marker (or the whole answer when there is none)."""
    t = _clean(answer)
    lines = [line for line in t.split("\n") if line.strip()]
    marked = [line for line in lines if _OUTPUT_RE.search(line)]
    if marked:
        line = marked[-1]
        payload = line[_OUTPUT_RE.search(line).end():]
        # "Output:" alone on its line: the payload is on the next non-empty line
        if not payload.strip():
            idx = lines.index(line)
            payload = lines[idx + 1] if idx + 1 < len(lines) else ""
        return _strip_quotes(payload)
    if len(lines) == 1:
        return _strip_quotes(lines[0])
    return _strip_quotes(" ".join(lines))


def _json_answer(answer: str) -> tuple[str, str] | None:
    """``{"object": ..., "description": ...}`` answers (some chat models insist on JSON)."""
    import json

    t = _clean(answer)
    start, end = t.find("{"), t.rfind("}")
    if start < 0 or end <= start:
        return None
    try:
        obj = json.loads(t[start:end + 1])
    except ValueError:
        return None
    if not isinstance(obj, dict):
        return None
    o = obj.get("object") or obj.get("interacting object") or obj.get("interacting_object")
    d = obj.get("description") or obj.get("holistic")
    if isinstance(o, str) and isinstance(d, str) and o.strip() and d.strip():
        return o.replace(",", " "), d
    return None


def parse_holistic(answer: str) -> tuple[str, str]:
    """``"Output: soccer ball, A woman is playing soccer..."`` -> ``("soccer ball", "A woman is ...")``.

    Raises :class:`MalformedAnswer` when there is no ``object, description`` split, or the object
    part is not a short noun phrase.
    """
    as_json = _json_answer(answer)
    if as_json is not None:
        payload = f"{as_json[0]}, {as_json[1]}"
    else:
        payload = output_line(answer)
    if _REFUSAL_RE.search(payload):
        raise MalformedAnswer(f"the model did not answer in the requested format: {answer.strip()[:120]!r}")
    if "," not in payload:
        raise MalformedAnswer(f"expected 'Output: {{object}}, {{description}}', got {answer.strip()[:120]!r}")
    obj, desc = payload.split(",", 1)
    obj = _strip_quotes(obj).strip(" .:;").strip()
    obj = re.sub(r"^(the|a|an)\s+", "", obj, flags=re.I).lower()
    desc = _strip_quotes(desc)
    if not obj or not desc:
        raise MalformedAnswer(f"empty object or description in {answer.strip()[:120]!r}")
    if len(obj.split()) > 6:
        raise MalformedAnswer(f"object {obj[:60]!r} is not a short noun phrase (answer {answer.strip()[:120]!r})")
    if not re.search(r"[A-Za-z]", desc):
        raise MalformedAnswer(f"description has no words in {answer.strip()[:120]!r}")
    desc = desc[0].upper() + desc[1:]
    if desc[-1] not in ".!?":
        desc += "."
    return obj, desc


def _map_phrase(phrase: str) -> list[str]:
    """Vocabulary names for one phrase; raises KeyError when it cannot be mapped safely."""
    if _VIEWER_WORDS.search(phrase) and _SIDE_RE.search(phrase):
        raise KeyError(phrase)
    try:
        return normalize_part(phrase)
    except KeyError:
        pass
    low = re.sub(r"[^a-z ]", " ", phrase.lower().replace("-", " "))
    words = [w for w in low.split() if w not in {"the", "his", "her", "their", "its", "a", "an", "of", "person", "s"}]
    sides = [w for w in words if w in {"left", "right", "both"}]
    rest = [w for w in words if w not in {"left", "right", "both"}]
    # the full rest, then shorter suffixes ("right hand fingers" -> "hand fingers" -> "fingers")
    for start in range(len(rest)):
        core = " ".join(rest[start:])
        try:
            return normalize_part(" ".join(sides + [core]))
        except KeyError:
            continue
    # and prefixes ("right hand fingers" -> "hand")
    for end in range(len(rest) - 1, 0, -1):
        core = " ".join(rest[:end])
        try:
            return normalize_part(" ".join(sides + [core]))
        except KeyError:
            continue
    raise KeyError(phrase)


def map_part_phrase(phrase: str) -> list[str]:
    """Vocabulary names for one body-part phrase ("his elbows", "right hand fingers"); [] if unmappable."""
    try:
        return _map_phrase(phrase)
    except KeyError:
        return []


def parse_contact(answer: str) -> ContactParse:
    """Parse a contact answer (``"Output: left hand, right hand"`` / ``"none"``) into vocabulary parts.

    Unmappable phrases are returned in ``unmapped`` (in order), never dropped.
    """
    payload = output_line(answer).rstrip(" .")
    result = ContactParse()
    if _REFUSAL_RE.search(payload):
        raise MalformedAnswer(f"the model did not answer in the requested format: {answer.strip()[:120]!r}")
    if not payload.strip():
        raise MalformedAnswer(f"empty contact answer {answer.strip()[:120]!r}")
    if _NONE_RE.match(payload):
        result.said_none = True
        return result
    for piece in re.split(r",|;|\band\b|\n|/|\+|&", payload):
        piece = piece.strip(" .:-\"'")
        if not piece:
            continue
        if _NONE_RE.match(piece):
            continue
        try:
            for name in _map_phrase(piece):
                if name not in result.parts:
                    result.parts.append(name)
        except KeyError:
            result.unmapped.append(piece)
    return result


def validate_parts(parts: list[str] | str, where: str) -> tuple[list[str], list[str]]:
    """Map a user-given contact list (list of names or one comma-separated string)."""
    if isinstance(parts, str):
        p = parse_contact(parts)
        return p.parts, p.unmapped
    names: list[str] = []
    bad: list[str] = []
    for item in parts:
        if not isinstance(item, str):
            raise TypeError(f"{where}: contact entries must be strings, got {item!r}")
        p = parse_contact(item)
        names += [n for n in p.parts if n not in names]
        bad += p.unmapped
    return names, bad


VOCABULARY_TEXT = ", ".join(PARTS)


def contact_parts_of(record: dict) -> list[str]:
    """The contact parts of a caption.json record: a list (or one comma-separated string) of part names, the
    literal "none" dropped; [] for a record without them."""
    contact = (record.get("contact") or []) if isinstance(record, dict) else []
    if isinstance(contact, str):
        contact = contact.split(",")
    return [c.strip() for c in (str(c) for c in contact) if c.strip() and c.strip().lower() != "none"]
