"""The paper's two-stage prompting (§S5): holistic first, then contact given the holistic answer.

Backend-independent: ``ask(prompt) -> answer`` sends one instruction together with the input image.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Callable

from stages.base import StageFailed
from stages.caption.parsing import MalformedAnswer, parse_contact, parse_holistic
from stages.caption.prompts import contact_prompt, holistic_prompt


@dataclass
class Caption:
    """What a backend produced, before relations are parsed and the file is written."""

    object: str
    holistic: str
    contact: list[str]
    raw: dict = field(default_factory=dict)


def caption_two_stage(ask: Callable[[str], str], backend: str, log: logging.Logger | None = None) -> Caption:
    """Run both prompts through ``ask``; malformed answers raise :class:`StageFailed` quoting the answer."""
    log = log or logging.getLogger("tehor")
    p_h = holistic_prompt()
    a_h = ask(p_h)
    try:
        obj, desc = parse_holistic(a_h)
    except MalformedAnswer as e:
        raise StageFailed(
            f"caption ({backend}): malformed holistic answer: {e}",
            hint="rerun, try another --model, or type it: --backend manual --object ... --description ...",
        ) from None
    p_c = contact_prompt(obj, desc)
    a_c = ask(p_c)
    try:
        c = parse_contact(a_c)
    except MalformedAnswer as e:
        raise StageFailed(
            f"caption ({backend}): malformed contact answer: {e}",
            hint="rerun, or fix it by hand with --edit",
        ) from None
    if c.unmapped:
        log.warning("caption: contact phrases not in the vocabulary (kept in raw.unmapped): %s", ", ".join(c.unmapped))
    return Caption(
        object=obj,
        holistic=desc,
        contact=c.parts,
        raw={"holistic_answer": a_h, "contact_answer": a_c, "unmapped": c.unmapped, "said_none": c.said_none},
    )
