"""Text guidance for the appearance loss L_appr: SDS (diffusers), CLIP (transformers) or none.

``load_guidance(kind, ...)`` returns a :class:`~stages.core.guidance.base.Guidance`; heavy
libraries are imported only inside the backend constructors.
"""

from stages.core.guidance.base import Guidance, GuidanceOutput, NoGuidance, load_guidance

__all__ = ["Guidance", "GuidanceOutput", "NoGuidance", "load_guidance"]
