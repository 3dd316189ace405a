"""Text captioning (paper §3.2, §S5): the holistic prompt P_holistic, the contact prompt P_contact
and, from them, the interaction relations used by the text relation prior."""
