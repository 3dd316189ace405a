"""The paper's two captioning instructions (supplementary §S5, Figs. S-captioning 1 and 2), verbatim.

The templates are Python format strings exactly as the paper's listings print them: ``{{...}}`` is a
literal ``{...}`` in the text sent to the model, ``{object}`` / ``{description}`` / ``{part_list}``
are filled in.  The paper elides the pre-defined part list ("head, hips, ..."); we fill it with the
shared vocabulary (``stages.core.body.vocabulary.PARTS``), head and hips first as in the paper.
"""

from __future__ import annotations

from stages.core.body.vocabulary import PARTS

PROMPT_VERSION = "tehor-s5-v1"

HOLISTIC_TEMPLATE = """### TASK ###
Your goal is to provide a detailed description of the given image, which depicts the interaction between a person and an object.

- Focus only on the person whose body center is closest to the image center.
- Identify the object most directly interacted with and state the action.
- Output must be one sentence, no explanations, labels, or reasoning.
- Additionally, explicitly output the single object that is most directly interacted with.

### OUTPUT FORMAT ###
Output: {{interacting object}}, {{description}}

### OUTPUT EXAMPLE ###
Example 1 - Output: soccer ball, A woman is playing soccer on a grassy field, dribbling the ball.
Example 2 - Output: small box, A man is seated on a small box with legs crossed.
Example 3 - Output: chair, A woman is moving a chair with one hand."""

CONTACT_TEMPLATE = """### TASK ###
Your goal is to list the body parts of the person in the given image that are in direct physical contact with the object.

- Choose ONLY from this pre-defined list   (multi-select allowed): {part_list}
- The interacting object and reference description are provided as follows: "{object}", "{description}".
- Focus only on the person whose body center is closest to the image center.
- Identify the object most directly interacted with and state the action.
- LEFT/RIGHT must be relative to the person (egocentric), not the viewer/camera.
- If no clear physical contact is visible, output none.

### OUTPUT FORMAT ###
Output: {{comma-separated list}}

### OUTPUT EXAMPLE ###
Example 1 - Output: left hand, right hand
Example 2 - Output: right foot
Example 3 - Output: none"""


def part_list_text() -> str:
    """The vocabulary as the comma-separated list the contact prompt offers (head, hips first)."""
    first = [p for p in ("head", "hips") if p in PARTS]
    return ", ".join(first + [p for p in PARTS if p not in first])


def holistic_prompt() -> str:
    """The instruction that asks for ``Output: {object}, {description}``."""
    return HOLISTIC_TEMPLATE.format()


def contact_prompt(object_name: str, description: str) -> str:
    """The instruction that asks for the contacting parts, given the holistic answer."""
    return CONTACT_TEMPLATE.format(part_list=part_list_text(), object=object_name, description=description)
