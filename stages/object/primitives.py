"""Primitive object shapes (box, cylinder, sphere) in the canonical frame, and per-category priors.

Canonical frame: centred, unit bounding-box diagonal, axes as the camera's (x right, y down,
z forward) so an upright object has its height along y.  A primitive's proportions come from the
object mask's aspect (height / width in pixels); its depth (z extent) is guessed equal to its width.
"""

from __future__ import annotations

import re

import numpy as np

PRIMITIVE_KINDS = ("box", "cylinder", "sphere")

# object word -> primitive kind (``--primitive auto``); words not listed fall back to "box"
KIND_BY_WORD: dict[str, str] = {
    **dict.fromkeys(["ball", "football", "basketball", "soccer ball", "volleyball", "baseball", "globe", "balloon",
                     "orange", "apple", "melon", "watermelon", "sphere"], "sphere"),
    **dict.fromkeys(["bottle", "cup", "can", "mug", "glass", "vase", "bucket", "jar", "barrel", "tube", "candle",
                     "thermos", "flask", "pot", "bin", "trash can", "cylinder", "drum", "bat", "umbrella", "stick",
                     "pole", "broom", "baseball bat", "tennis racket", "racket"], "cylinder"),
    **dict.fromkeys(["box", "chair", "table", "desk", "suitcase", "bag", "backpack", "book", "laptop", "keyboard",
                     "monitor", "tv", "television", "bench", "stool", "sofa", "couch", "bed", "cabinet", "drawer",
                     "skateboard", "surfboard", "board", "phone", "cell phone", "handbag", "crate", "case",
                     "bicycle", "bike", "motorcycle"], "box"),
}

# object word -> typical bounding-box diagonal in metres (the pose init's metric size prior)
SIZE_BY_WORD_M: dict[str, float] = {
    "ball": 0.35, "football": 0.3, "basketball": 0.4, "soccer ball": 0.38, "volleyball": 0.36, "baseball": 0.13,
    "balloon": 0.5, "orange": 0.13, "apple": 0.13, "globe": 0.5, "melon": 0.35, "watermelon": 0.45,
    "bottle": 0.28, "cup": 0.14, "can": 0.14, "mug": 0.14, "glass": 0.16, "vase": 0.4, "bucket": 0.4, "jar": 0.22,
    "barrel": 1.1, "candle": 0.2, "thermos": 0.32, "flask": 0.25, "pot": 0.35, "bin": 0.8, "trash can": 0.9,
    "drum": 0.6, "bat": 0.85, "baseball bat": 0.85, "umbrella": 1.0, "stick": 1.2, "pole": 1.8, "broom": 1.4,
    "racket": 0.7, "tennis racket": 0.7, "box": 0.6, "chair": 1.2, "table": 1.6, "desk": 1.6, "suitcase": 0.8,
    "bag": 0.6, "backpack": 0.6, "handbag": 0.45, "book": 0.32, "laptop": 0.45, "keyboard": 0.5, "monitor": 0.7,
    "tv": 1.2, "television": 1.2, "bench": 1.7, "stool": 0.8, "sofa": 2.2, "couch": 2.2, "bed": 2.4,
    "cabinet": 1.5, "drawer": 1.0, "skateboard": 0.85, "surfboard": 2.1, "board": 1.0, "phone": 0.16,
    "cell phone": 0.16, "crate": 0.7, "case": 0.5, "bicycle": 1.9, "bike": 1.9, "motorcycle": 2.3,
}
DEFAULT_SIZE_M = 0.6

# categories that stand on the floor (init-object puts them on it when nothing touches them)
FLOOR_STANDING: frozenset[str] = frozenset([
    "chair", "table", "desk", "bench", "stool", "sofa", "couch", "bed", "cabinet", "drawer", "bin", "trash can",
    "bicycle", "bike", "motorcycle", "tv stand", "shelf", "bookshelf", "wardrobe", "fridge", "refrigerator",
])


def _normalize_word(word: str | None) -> str:
    w = (word or "").strip().lower()
    w = re.sub(r"^(a|an|the)\s+", "", w)
    return w


def _lookup(word: str | None, table: dict):
    """Exact word, then its singular, then the last word of a phrase ('red plastic bottles' -> 'bottle')."""
    w = _normalize_word(word)
    candidates = [w, w.rstrip("s"), w[:-2] if w.endswith("es") else w]
    last = w.split()[-1] if w.split() else ""
    candidates += [last, last.rstrip("s"), last[:-2] if last.endswith("es") else last]
    for c in candidates:
        if c in table:
            return table[c]
    return None


def kind_for_object(word: str | None) -> str:
    """``--primitive auto``: the primitive kind for an object word (ball -> sphere, bottle -> cylinder, else box)."""
    return _lookup(word, KIND_BY_WORD) or "box"


def is_floor_standing(word: str | None) -> bool:
    """Whether an object word names furniture-like things that stand on the floor (chair, table, ...)."""
    return _lookup(word, dict.fromkeys(FLOOR_STANDING, True)) is not None


def size_for_object(word: str | None) -> float:
    """Typical bbox diagonal (metres) for an object word; :data:`DEFAULT_SIZE_M` when unknown."""
    return float(_lookup(word, SIZE_BY_WORD_M) or DEFAULT_SIZE_M)


def primitive_extents(kind: str, aspect: float = 1.0) -> np.ndarray:
    """Unit-diagonal (x, y, z) extents of a primitive for a mask aspect = height / width."""
    if kind not in PRIMITIVE_KINDS:
        raise ValueError(f"unknown primitive {kind!r}; use one of {', '.join(PRIMITIVE_KINDS)}")
    a = float(np.clip(aspect, 0.05, 20.0))
    if kind == "sphere":
        e = np.ones(3)
    else:  # width 1, height a, depth = width
        e = np.array([1.0, a, 1.0])
    return e / np.linalg.norm(e)


def primitive_mesh(kind: str, aspect: float | tuple[float, float, float] = 1.0, sections: int = 32,
                   color: tuple[float, float, float] = (0.6, 0.6, 0.6)):
    """A canonical primitive ``trimesh.Trimesh`` (centred, unit bbox diagonal, vertex colours ``color``).

    kind: "box" | "cylinder" (axis along y) | "sphere".  aspect: mask height / width, or explicit
    (x, y, z) extents (rescaled to unit diagonal).  sections: angular resolution of cylinder/sphere.
    """
    import trimesh

    if isinstance(aspect, (tuple, list, np.ndarray)):
        e = np.asarray(aspect, dtype=np.float64).reshape(3)
        if not (np.isfinite(e).all() and (e > 0).all()):
            raise ValueError(f"primitive extents must be positive, got {tuple(e)}")
        e = e / np.linalg.norm(e)
        if kind == "sphere":
            e = np.full(3, 1 / np.sqrt(3))
    else:
        e = primitive_extents(kind, aspect)
    if kind == "box":
        mesh = trimesh.creation.box(extents=e)
        mesh = mesh.subdivide().subdivide()  # more vertices: smoother silhouettes and denser Gaussians
    elif kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=0.5, height=1.0, sections=sections)
        rot = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1]])  # z axis -> y axis
        mesh.apply_transform(rot)
        mesh.apply_scale(1.0)
        mesh.vertices = mesh.vertices * e[None, :] / np.ptp(mesh.vertices, axis=0)[None, :]
    elif kind == "sphere":
        mesh = trimesh.creation.uv_sphere(radius=0.5, count=[sections // 2 + 1, sections])
        mesh.vertices = mesh.vertices * e[None, :] / np.ptp(mesh.vertices, axis=0)[None, :]
    else:
        raise ValueError(f"unknown primitive {kind!r}; use one of {', '.join(PRIMITIVE_KINDS)}")
    v = np.asarray(mesh.vertices)
    mesh.vertices = v - 0.5 * (v.min(0) + v.max(0))
    rgba = np.array([*(np.clip(color, 0, 1) * 255 + 0.5).astype(np.uint8), 255], dtype=np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile(rgba, (len(mesh.vertices), 1)))
    return mesh


def primitive_symmetries(kind: str, aspect: float | tuple[float, float, float] = 1.0,
                         n_continuous: int = 36) -> list[np.ndarray]:
    """Rotations S (canonical frame) that map the primitive onto itself (for rotation errors modulo symmetry).

    Box: 180 deg about each axis, plus 90 deg turns about an axis whose two other extents are equal
    (``aspect`` as for :func:`primitive_mesh`: mask aspect, or explicit extents).
    Cylinder: ``n_continuous`` turns about y, each with and without a 180 deg flip about x.
    Sphere: every rotation; returns [] and callers should not score its rotation.
    """
    from stages.object.pose import axis_angle_to_matrix

    if isinstance(aspect, (tuple, list, np.ndarray)):
        e = np.asarray(aspect, np.float64).reshape(3)
    else:
        e = primitive_extents(kind, aspect) if kind in PRIMITIVE_KINDS else np.ones(3)
    axes = np.eye(3)
    if kind == "box":
        group = [np.eye(3)] + [axis_angle_to_matrix(axes[i] * np.pi) for i in range(3)]
        for i in range(3):
            j, k = [x for x in range(3) if x != i]
            if abs(e[j] - e[k]) < 1e-6 * max(e[j], e[k]):
                quarter = axis_angle_to_matrix(axes[i] * np.pi / 2)
                group += [quarter @ G for G in group]
        uniq: list[np.ndarray] = []
        for G in group:
            if not any(np.abs(G - U).max() < 1e-9 for U in uniq):
                uniq.append(G)
        return uniq
    if kind == "cylinder":
        about_y = [axis_angle_to_matrix(np.array([0, 2 * np.pi * k / n_continuous, 0])) for k in range(n_continuous)]
        flip = axis_angle_to_matrix(np.array([np.pi, 0, 0]))
        return [Y @ F for Y in about_y for F in (np.eye(3), flip)]
    return []
