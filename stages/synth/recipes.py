"""Scenario recipes: a body pose, an object and how it is placed, and the caption of the interaction.

Poses are written in the body model's *body frame* at rest (``stages.core.body.params``: x = the
person's left, y = down, the person faces -z) as **aims**: "point bone B (from its head towards the head of
bone C) along direction d", solved in kinematic order by :mod:`stages.synth.posing`, plus plain
extra rotations (axis-angle, degrees) for twists and head turns.  Directions use the names
below so recipes read like the interaction they describe.

Placement (:mod:`stages.synth.placement`) puts the object relative to the posed body: touching a
body part without penetrating (contact scenarios) or at a stated clearance (non-contact ones).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Directions in the body frame: +x is the person's left, +y is down, the person faces -z.
FORWARD = (0.0, 0.0, -1.0)
BACK = (0.0, 0.0, 1.0)
UP = (0.0, -1.0, 0.0)
DOWN = (0.0, 1.0, 0.0)
LEFT = (1.0, 0.0, 0.0)
RIGHT = (-1.0, 0.0, 0.0)


def mix(*weighted: tuple[float, tuple[float, float, float]]) -> tuple[float, float, float]:
    """A unit direction from weighted named directions, e.g. ``mix((1, FORWARD), (0.5, DOWN))``."""
    v = sum(w * np.asarray(d, dtype=np.float64) for w, d in weighted)
    v = v / np.linalg.norm(v)
    return (float(v[0]), float(v[1]), float(v[2]))


# Bone chains of the Anny rig aimed by recipes: name -> (bone, bone whose head is the tip).
LIMBS = {
    "right upper arm": ("upperarm01.R", "lowerarm01.R"),
    "right forearm": ("lowerarm01.R", "wrist.R"),
    "left upper arm": ("upperarm01.L", "lowerarm01.L"),
    "left forearm": ("lowerarm01.L", "wrist.L"),
    "right thigh": ("upperleg01.R", "lowerleg01.R"),
    "right shin": ("lowerleg01.R", "foot.R"),
    "left thigh": ("upperleg01.L", "lowerleg01.L"),
    "left shin": ("lowerleg01.L", "foot.L"),
}


@dataclass(frozen=True)
class Placement:
    """How the object is put in the scene.

    ``mode``:
      - ``"touch"``: the object's centre lies along ``direction`` from the centroid of ``parts``,
        moved until its surface is ``gap`` metres from those parts' vertices, with no body vertex inside.
      - ``"between_hands"``: a box squeezed between both palms (its width is fitted to them).
      - ``"seat"``: a chair under the hips, seat at buttock height, feet on the floor.
      - ``"under"``: the object rests on the floor under ``parts`` (touching them from below).
      - ``"free"``: the object's centre at ``offset`` (metres, body-frame axes) from the centroid
        of ``parts``, ``on_floor`` optionally dropping it to the floor; at least ``clearance`` from the body.
    """

    mode: str
    parts: tuple[str, ...] = ()
    direction: tuple[float, float, float] = FORWARD
    gap: float = 0.004
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    on_floor: bool = False
    clearance: float = 0.12
    tilt_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)  # object rotation (axis-angle) before placing


@dataclass(frozen=True)
class Scenario:
    """A named recipe.  ``object_kinds``: candidate (kind, size range min/max (x, y, z)) pairs."""

    name: str
    contact: bool
    aims: dict[str, tuple[float, float, float]]
    placement: Placement
    object_kinds: tuple[tuple[str, str, tuple[float, float, float], tuple[float, float, float]], ...]
    sentence: str  # "{obj}" is replaced by the object word
    contact_parts: tuple[str, ...] = ()
    extra_rotations: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    # after placement, turn a bone so that a body axis points at the object's centre (the text says the
    # person looks / points at it, so the GT must satisfy it): (bone, "gaze" | "point right" | "point left")
    aim_at_object: tuple[tuple[str, str], ...] = ()

    def caption(self, object_word: str) -> dict:
        return {
            "object": object_word,
            "description": self.sentence.format(obj=object_word),
            "contact": list(self.contact_parts),
        }


_RELAXED_ARMS = {
    "right upper arm": mix((1, DOWN), (0.18, RIGHT), (0.05, FORWARD)),
    "right forearm": mix((1, DOWN), (0.12, RIGHT), (0.25, FORWARD)),
    "left upper arm": mix((1, DOWN), (0.18, LEFT), (0.05, FORWARD)),
    "left forearm": mix((1, DOWN), (0.12, LEFT), (0.25, FORWARD)),
}

SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in [
        # ---------------------------------------------------------------- contact
        Scenario(
            name="hold-right-hand",
            contact=True,
            aims={
                **_RELAXED_ARMS,
                "right upper arm": mix((1, DOWN), (0.2, RIGHT), (0.15, FORWARD)),
                "right forearm": mix((1, FORWARD), (0.15, DOWN), (0.1, RIGHT)),
            },
            placement=Placement(mode="touch", parts=("right hand",), direction=mix((1, LEFT), (0.3, FORWARD))),
            object_kinds=(
                ("bottle", "bottle", (0.07, 0.07, 0.22), (0.09, 0.09, 0.30)),
                ("cylinder", "can", (0.07, 0.07, 0.12), (0.09, 0.09, 0.16)),
                ("box", "box", (0.10, 0.10, 0.14), (0.16, 0.14, 0.22)),
            ),
            sentence="A person is holding a {obj} in their right hand.",
            contact_parts=("right hand",),
        ),
        Scenario(
            name="hold-both-hands",
            contact=True,
            aims={
                "right upper arm": mix((1, DOWN), (0.35, FORWARD), (0.05, RIGHT)),
                "right forearm": mix((1, FORWARD), (0.03, LEFT), (0.1, UP)),
                "left upper arm": mix((1, DOWN), (0.35, FORWARD), (0.05, LEFT)),
                "left forearm": mix((1, FORWARD), (0.03, RIGHT), (0.1, UP)),
            },
            placement=Placement(mode="between_hands", parts=("left hand", "right hand")),
            object_kinds=(("box", "box", (0.2, 0.2, 0.2), (0.3, 0.3, 0.3)),),
            sentence="A person is carrying a {obj} with both hands in front of their chest.",
            contact_parts=("left hand", "right hand"),
        ),
        Scenario(
            name="sit-on",
            contact=True,
            aims={
                **_RELAXED_ARMS,
                "right forearm": mix((1, FORWARD), (0.6, DOWN)),
                "left forearm": mix((1, FORWARD), (0.6, DOWN)),
                "right thigh": mix((1, FORWARD), (0.08, RIGHT)),
                "left thigh": mix((1, FORWARD), (0.08, LEFT)),
                "right shin": DOWN,
                "left shin": DOWN,
            },
            placement=Placement(mode="seat", parts=("hips",)),
            object_kinds=(("chair", "chair", (0.42, 0.42, 0.8), (0.5, 0.5, 0.95)),),
            sentence="A person is sitting on a {obj}.",
            contact_parts=("hips", "left thigh", "right thigh"),
        ),
        Scenario(
            name="foot-on-ball",
            contact=True,
            aims={
                **_RELAXED_ARMS,
                "right thigh": mix((1, DOWN), (1.6, FORWARD), (0.05, RIGHT)),
                "right shin": mix((1, DOWN), (0.1, FORWARD)),
            },
            placement=Placement(mode="under", parts=("right foot",)),
            object_kinds=(("sphere", "ball", (0.2, 0.2, 0.2), (0.26, 0.26, 0.26)),),
            sentence="A person is resting their right foot on a {obj}.",
            contact_parts=("right foot",),
        ),
        Scenario(
            name="carry-on-shoulder",
            contact=True,
            aims={
                **_RELAXED_ARMS,
                "right upper arm": mix((1, DOWN), (0.35, RIGHT)),
                "right forearm": mix((1, DOWN), (0.3, RIGHT), (0.3, FORWARD)),
            },
            extra_rotations={"neck01": (0.0, 0.0, 20.0)},  # head tilted to the left, away from the load
            placement=Placement(mode="touch", parts=("right shoulder",), direction=mix((1, UP), (0.5, RIGHT))),
            object_kinds=(
                ("box", "box", (0.2, 0.2, 0.16), (0.28, 0.3, 0.22)),
                ("cylinder", "barrel", (0.2, 0.2, 0.22), (0.26, 0.26, 0.28)),
            ),
            sentence="A person is carrying a {obj} on their right shoulder.",
            contact_parts=("right shoulder",),
        ),
        # ---------------------------------------------------------------- non-contact
        Scenario(
            name="look-at",
            contact=False,
            aims=dict(_RELAXED_ARMS),
            extra_rotations={"neck01": (25.0, 30.0, 0.0)},  # look down (+x) and to the right (+y)
            placement=Placement(mode="free", parts=("head",), offset=(-0.55, 0.0, -0.8), on_floor=True),
            aim_at_object=(("neck01", "gaze"),),
            object_kinds=(
                ("box", "box", (0.25, 0.25, 0.25), (0.4, 0.35, 0.4)),
                ("sphere", "ball", (0.2, 0.2, 0.2), (0.3, 0.3, 0.3)),
            ),
            sentence="A person is looking at a {obj} on the floor to their right.",
        ),
        Scenario(
            name="point-at",
            contact=False,
            aims={**_RELAXED_ARMS, "right upper arm": mix((1, FORWARD), (0.7, RIGHT), (0.3, DOWN)),
                  "right forearm": mix((1, FORWARD), (0.7, RIGHT), (0.4, DOWN))},
            placement=Placement(mode="free", parts=("right hand",), offset=(-0.6, 0.0, -0.7), on_floor=True),
            aim_at_object=(("upperarm01.R", "point right"),),
            object_kinds=(
                ("sphere", "ball", (0.2, 0.2, 0.2), (0.3, 0.3, 0.3)),
                ("box", "box", (0.25, 0.25, 0.25), (0.35, 0.35, 0.35)),
            ),
            sentence="A person is pointing at a {obj} on the floor.",
        ),
        Scenario(
            name="reach-toward",
            contact=False,
            aims={**_RELAXED_ARMS, "right upper arm": mix((1, FORWARD), (0.15, RIGHT)),
                  "right forearm": mix((1, FORWARD), (0.1, RIGHT))},
            placement=Placement(mode="free", parts=("right hand",), offset=(0.0, 0.0, -0.22), clearance=0.1),
            object_kinds=(
                ("bottle", "bottle", (0.07, 0.07, 0.22), (0.09, 0.09, 0.3)),
                ("box", "box", (0.12, 0.12, 0.12), (0.2, 0.2, 0.2)),
            ),
            sentence="A person is reaching toward a {obj} in front of them.",
        ),
        Scenario(
            name="about-to-catch",
            contact=False,
            aims={
                "right upper arm": mix((1, FORWARD), (0.4, DOWN), (0.15, RIGHT)),
                "right forearm": mix((1, FORWARD), (0.5, UP), (0.1, LEFT)),
                "left upper arm": mix((1, FORWARD), (0.4, DOWN), (0.15, LEFT)),
                "left forearm": mix((1, FORWARD), (0.5, UP), (0.1, RIGHT)),
            },
            placement=Placement(mode="free", parts=("left hand", "right hand"), offset=(0.0, -0.12, -0.35),
                                clearance=0.15),
            object_kinds=(("sphere", "ball", (0.2, 0.2, 0.2), (0.26, 0.26, 0.26)),),
            sentence="A person is about to catch a {obj} flying toward them.",
        ),
        Scenario(
            name="stand-next-to",
            contact=False,
            aims=dict(_RELAXED_ARMS),
            placement=Placement(mode="free", parts=("hips",), offset=(0.75, 0.0, -0.1), on_floor=True,
                                clearance=0.2),
            object_kinds=(
                ("chair", "chair", (0.42, 0.42, 0.8), (0.5, 0.5, 0.95)),
                ("table", "table", (0.6, 0.5, 0.7), (0.9, 0.7, 0.8)),
            ),
            sentence="A person is standing next to a {obj}.",
        ),
    ]
}

CONTACT = tuple(n for n, s in SCENARIOS.items() if s.contact)
NON_CONTACT = tuple(n for n, s in SCENARIOS.items() if not s.contact)


def get_scenario(name: str) -> Scenario:
    """The named scenario; ValueError listing the names when unknown."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; choose one of: {', '.join(SCENARIOS)}")
    return SCENARIOS[name]
