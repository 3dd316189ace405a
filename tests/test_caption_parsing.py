"""The paper's prompts and the strict-but-forgiving answer parsing."""

from __future__ import annotations

import pytest

from stages.caption.parsing import MalformedAnswer, parse_contact, parse_holistic
from stages.caption.prompts import (
    CONTACT_TEMPLATE,
    HOLISTIC_TEMPLATE,
    contact_prompt,
    holistic_prompt,
    part_list_text,
)
from stages.core.body.vocabulary import PARTS


def test_prompts_are_the_papers():
    h = holistic_prompt()
    assert h.startswith("### TASK ###\nYour goal is to provide a detailed description of the given image")
    assert "Output: {interacting object}, {description}" in h
    assert "Example 2 - Output: small box, A man is seated on a small box with legs crossed." in h
    c = contact_prompt("chair", "A woman is moving a chair with one hand.")
    assert '"chair", "A woman is moving a chair with one hand."' in c
    assert "LEFT/RIGHT must be relative to the person (egocentric), not the viewer/camera." in c
    assert "Output: {comma-separated list}" in c and c.endswith("Example 3 - Output: none")
    assert "(multi-select allowed): head, hips, " in c
    assert sorted(part_list_text().split(", ")) == sorted(PARTS)
    assert "{{" not in h and "{{" not in c  # the templates' literal braces are rendered single
    assert '"{object}", "{description}"' in CONTACT_TEMPLATE and "{{interacting object}}" in HOLISTIC_TEMPLATE


@pytest.mark.parametrize("answer, obj, desc", [
    ("Output: soccer ball, A woman is playing soccer on a grassy field, dribbling the ball.",
     "soccer ball", "A woman is playing soccer on a grassy field, dribbling the ball."),
    ("**Output:** chair, a man sits on a chair", "chair", "A man sits on a chair."),
    ('Output: "The box", "A man is seated on a small box."', "box", "A man is seated on a small box."),
    ("Here is the answer.\nOutput: skateboard, A boy rides a skateboard.", "skateboard", "A boy rides a skateboard."),
    ("Output:\nkite, A girl flies a kite.", "kite", "A girl flies a kite."),
    ("cup, A woman holds a cup.", "cup", "A woman holds a cup."),
    ("Output: {frisbee}, {A man is about to catch a frisbee.}", "frisbee", "A man is about to catch a frisbee."),
    ('```json\n{"object": "bench", "description": "A man lies on a bench."}\n```', "bench", "A man lies on a bench."),
])
def test_holistic_forgiving(answer, obj, desc):
    assert parse_holistic(answer) == (obj, desc)


@pytest.mark.parametrize("answer", [
    "", "A man sits on a chair.", "Output: chair", "Output: , something",
    "I'm sorry, I cannot describe people.",
    "Output: a very long rambling object phrase that is not a noun, A man.",
])
def test_holistic_strict(answer):
    with pytest.raises(MalformedAnswer):
        parse_holistic(answer)


@pytest.mark.parametrize("answer, parts, unmapped", [
    ("Output: left hand, right hand", ["left hand", "right hand"], []),
    ("Output: right foot", ["right foot"], []),
    ("Output: none", [], []),
    ("None.", [], []),
    ("**Output:** Right Palm and left knee.", ["right hand", "left knee"], []),
    ("both feet", ["left foot", "right foot"], []),
    ("the left buttock, backside", ["hips"], []),
    ("right hand fingers", ["right hand"], []),
    ("upper thighs", ["left thigh", "right thigh"], []),
    ("left hand, banana", ["left hand"], ["banana"]),
    ("the viewer's left hand, head", ["head"], ["the viewer's left hand"]),
    ("hand on the camera's right", [], ["hand on the camera's right"]),
    ("Output: {left hand, right hand}", ["left hand", "right hand"], []),
    ("Output: [hips]", ["hips"], []),
])
def test_contact(answer, parts, unmapped):
    p = parse_contact(answer)
    assert p.parts == parts and p.unmapped == unmapped
    assert all(x in PARTS for x in p.parts)


def test_contact_none_flag_and_empty():
    assert parse_contact("Output: none").said_none
    assert not parse_contact("left hand").said_none
    with pytest.raises(MalformedAnswer):
        parse_contact("Output:")
    with pytest.raises(MalformedAnswer):
        parse_contact("Sorry, I am unable to see the person")
