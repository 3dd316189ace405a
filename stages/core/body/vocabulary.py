"""The body-part vocabulary shared by captioning, the contact loss and evaluation.

Names are egocentric (left/right relative to the person).  ``normalize_part`` maps free text
("palm", "butt", "lap", "L hand") to vocabulary names; it returns [] for "none" and raises
``KeyError`` for text it cannot map (callers keep that text in ``raw`` and report it).
"""

from __future__ import annotations

import re

SIDED = ("shoulder", "upper arm", "forearm", "hand", "thigh", "knee", "lower leg", "foot")
CENTRAL = ("head", "neck", "chest", "back", "hips")

PARTS: tuple[str, ...] = CENTRAL + tuple(f"{side} {p}" for p in SIDED for side in ("left", "right"))

# Phrases (without side) mapped to a base part name; a side word before/after is kept.
SYNONYMS: dict[str, str] = {
    "face": "head", "forehead": "head", "chin": "head", "mouth": "head", "cheek": "head", "ear": "head",
    "skull": "head", "nose": "head",
    "throat": "neck", "nape": "neck",
    "torso": "chest", "breast": "chest", "belly": "chest", "stomach": "chest", "abdomen": "chest",
    "trunk": "chest", "upper body": "chest", "front": "chest",
    "upper back": "back", "lower back": "back", "spine": "back",
    "hip": "hips", "pelvis": "hips", "butt": "hips", "buttocks": "hips", "bottom": "hips", "bum": "hips",
    "glutes": "hips", "seat": "hips", "waist": "hips", "rear": "hips",
    "arm": "upper arm", "upperarm": "upper arm", "bicep": "upper arm", "biceps": "upper arm",
    "elbow": "forearm", "lower arm": "forearm", "wrist": "forearm",
    "palm": "hand", "fingers": "hand", "finger": "hand", "fist": "hand", "thumb": "hand", "fingertips": "hand",
    "lap": "thigh", "upper leg": "thigh", "thighs": "thigh",
    "knees": "knee", "shin": "lower leg", "calf": "lower leg", "leg": "lower leg", "ankle": "lower leg",
    "feet": "foot", "toe": "foot", "toes": "foot", "heel": "foot", "sole": "foot",
    # phrases VLMs use in contact answers
    "buttock": "hips", "backside": "hips", "rear end": "hips", "behind": "hips", "groin": "hips",
    "crotch": "hips", "sit bones": "hips", "upper thigh": "thigh", "upper thighs": "thigh",
    "inner thigh": "thigh", "hamstring": "thigh", "quad": "thigh", "quads": "thigh",
    "instep": "foot", "ball of foot": "foot", "arch": "foot", "shoe": "foot", "shoes": "foot",
    "sneaker": "foot", "boot": "foot", "boots": "foot",
    "knuckles": "hand", "knuckle": "hand", "grip": "hand", "fingertip": "hand", "index finger": "hand",
    "elbows": "forearm",
    "head top": "head", "top of head": "head", "temple": "head", "jaw": "head", "lips": "head", "teeth": "head",
    "collarbone": "chest", "ribs": "chest", "side": "chest", "midriff": "chest",
    "shoulder blade": "back", "shoulder blades": "back",
    "shoulders": "shoulder", "hands": "hand", "forearms": "forearm", "arms": "upper arm", "legs": "lower leg",
}
BASES = set(CENTRAL) | set(SIDED)
_SIDE_WORDS = {"left": "left", "l": "left", "right": "right", "r": "right"}
_BOTH_WORDS = {"both", "two", "either"}
_NONE_WORDS = {"none", "no contact", "nothing", "n/a", "na", "no", ""}


def _base_name(text: str) -> str:
    if text in BASES:
        return text
    if text in SYNONYMS:
        return SYNONYMS[text]
    if text.endswith("s") and text[:-1] in BASES:
        return text[:-1]
    raise KeyError(text)


def normalize_part(text: str) -> list[str]:
    """Map one part phrase to vocabulary names (a sided part without a side gives both sides).

    >>> normalize_part("Right palm")
    ['right hand']
    >>> normalize_part("both feet")
    ['left foot', 'right foot']
    >>> normalize_part("butt")
    ['hips']
    """
    t = re.sub(r"[^a-z/ ]", " ", text.lower().replace("-", " ").replace("_", " "))
    t = re.sub(r"\b(the|his|her|their|its|a|an|person s|person|of)\b", " ", t)
    t = " ".join(t.split())
    if t in _NONE_WORDS:
        return []
    words = t.split()
    side = None
    both = False
    rest = []
    for w in words:
        if w in _SIDE_WORDS and side is None:
            side = _SIDE_WORDS[w]
        elif w in _BOTH_WORDS:
            both = True
        else:
            rest.append(w)
    base = _base_name(" ".join(rest))
    if base in CENTRAL:
        return [base]
    if side and not both:
        return [f"{side} {base}"]
    return [f"left {base}", f"right {base}"]


def mirror(part: str) -> str:
    """'left hand' <-> 'right hand'; central parts map to themselves."""
    if part.startswith("left "):
        return "right " + part[5:]
    if part.startswith("right "):
        return "left " + part[6:]
    return part
