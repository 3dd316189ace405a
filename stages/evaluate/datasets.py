"""Dataset adapters: one dataset sample folder -> a tehor workspace with its GT in ``WS/gt/``.

The workspace gets ``input.png`` (the image unresized, so GT and camera frames agree),
``camera.json``, ``masks/human.png`` / ``masks/object.png`` when the dataset has them, and ``gt/``
in the layout of :mod:`stages.evaluate.gt` (``human_mesh.ply``, ``object_mesh.<ext>``,
``meta.json`` with dataset, sample, pelvis when known, and ``human_contact.npy`` when labelled).

Open3DHOI sample (``image.jpg``, ``person_mask.png``, ``object_mask.png``,
``smplx_parameters.json``, ``object_mesh.obj``): the SMPL-X parameters and the object mesh are
in the camera frame.  The GT human is the SMPL-X mesh, which needs the SMPL-X model files
(``smplx_dir``) unless the JSON already holds ``vertices`` (+ ``faces``).  Optional JSON keys
``focal`` ([fx, fy] or f) / ``princpt`` ([cx, cy]) or ``K`` give the intrinsics; ``object_R`` /
``object_t`` (/ ``object_s``) pose the object mesh if it is canonical.

BEHAVE frame (``k1.color.jpg``, ``k1.person_mask.jpg``, ``k1.obj_rend_mask.jpg``,
``person/fit02/person_fit.ply``, ``<object>/fit01/<object>_fit.ply``): the fits are meshes in the
k1 camera frame, so no body model is needed; other Kinects need ``calib`` (JSON with ``R``, ``t``:
k1 -> that camera).  The SMPL-H root is unknown without the model, so ``--align root`` falls back
to the surface centroid there (stated in eval.json).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from stages.base import BackendUnavailable, UsageError

DATASETS = ("open3dhoi", "behave")


def _write_image(src: Path, dst: Path) -> tuple[int, int]:
    from stages.core.imageio import read_rgb, write_rgb

    try:
        rgb = read_rgb(src)
    except OSError as e:
        raise UsageError(f"{src}: cannot read image ({e})") from None
    dst.parent.mkdir(parents=True, exist_ok=True)
    write_rgb(dst, rgb)
    return rgb.shape[1], rgb.shape[0]


def _write_mask(src: Path, dst: Path) -> None:
    from stages.core.imageio import read_mask, write_mask

    if src.is_file():
        dst.parent.mkdir(parents=True, exist_ok=True)
        write_mask(dst, read_mask(src))


def _camera_json(ws: Path, w: int, h: int, K: np.ndarray | None, source: str) -> None:
    from stages.core.camera import Camera

    if K is None:
        cam, source = Camera.from_fov(w, h), "default 60° field of view (the dataset gave no intrinsics)"
    else:
        cam = Camera(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), w, h)
    (ws / "camera.json").write_text(json.dumps({**cam.to_dict(), "source": source}, indent=2) + "\n")


def _intrinsics(d: dict, w: int, h: int) -> np.ndarray | None:
    if "K" in d:
        return np.asarray(d["K"], float).reshape(3, 3)
    if "focal" in d:
        f = np.atleast_1d(np.asarray(d["focal"], float)).reshape(-1)
        c = np.asarray(d.get("princpt", [w / 2, h / 2]), float).reshape(2)
        return np.array([[f[0], 0, c[0]], [0, f[-1], c[1]], [0, 0, 1.0]])
    return None


def _save_mesh(v: np.ndarray, f: np.ndarray, path: Path) -> None:
    import trimesh

    path.parent.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(np.asarray(v), np.asarray(f), process=False).export(path)


def import_open3dhoi(sample: Path, ws: Path, smplx_dir: str | None = None) -> Path:
    """Turn an Open3DHOI sample folder into workspace ``ws`` (created).  Returns ``ws``."""
    from stages.core.geometry import as_vf, load_mesh

    sample, ws = Path(sample), Path(ws)
    for name in ("image.jpg", "smplx_parameters.json", "object_mesh.obj"):
        if not (sample / name).is_file():
            raise UsageError(f"{sample}: not an Open3DHOI sample (missing {name})")
    try:
        d = json.loads((sample / "smplx_parameters.json").read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise UsageError(f"{sample / 'smplx_parameters.json'}: not valid JSON ({e})") from None
    if isinstance(d, list):
        d = d[0] if d else {}
    if "vertices" in d and "faces" in d:
        hv, hf = np.asarray(d["vertices"], float).reshape(-1, 3), np.asarray(d["faces"], np.int64).reshape(-1, 3)
        pelvis = np.asarray(d["pelvis"], float) if "pelvis" in d else None
    else:
        if not smplx_dir:
            raise BackendUnavailable(f"{sample}: the Open3DHOI GT human is an SMPL-X body; building its mesh needs "
                                     "the SMPL-X model files", hint="pass --smplx-dir DIR (SMPLX_NEUTRAL.npz) and "
                                     "pip install smplx")
        import torch

        from stages.core.body import load_body_model

        body = load_body_model("smplx", smplx_dir=smplx_dir)
        with torch.no_grad():
            out = body.forward(body.params_from_smplx(d))
        hv, hf = out.vertices.double().numpy(), body.faces.numpy()
        pelvis = out.joints[body.joint_index("pelvis")].double().numpy()
    try:
        ov, of = as_vf(load_mesh(sample / "object_mesh.obj"))
    except ValueError as e:
        raise UsageError(str(e)) from None
    if "object_R" in d:
        R = np.asarray(d["object_R"], float).reshape(3, 3)
        ov = float(d.get("object_s", 1.0)) * ov @ R.T + np.asarray(d.get("object_t", [0, 0, 0]), float)
    ws.mkdir(parents=True, exist_ok=True)
    w, h = _write_image(sample / "image.jpg", ws / "input.png")
    _camera_json(ws, w, h, _intrinsics(d, w, h), "open3dhoi smplx_parameters.json")
    _write_mask(sample / "person_mask.png", ws / "masks/human.png")
    _write_mask(sample / "object_mask.png", ws / "masks/object.png")
    _save_mesh(hv, hf, ws / "gt/human_mesh.ply")
    _save_mesh(ov, of, ws / "gt/object_mesh.ply")
    meta = {"dataset": "open3dhoi", "sample": sample.name, "source": str(sample)}
    for key in ("category", "object", "object_category", "caption", "description"):
        if key in d:
            meta[key] = d[key]
    if pelvis is not None:
        meta["pelvis"] = np.asarray(pelvis, float).tolist()
    _finish_meta(ws, meta)
    return ws


def import_behave(frame: Path, ws: Path, kinect: str = "k1", calib: Path | None = None,
                  intrinsics: Path | None = None) -> Path:
    """Turn a BEHAVE frame folder into workspace ``ws``.  ``calib``: JSON {R, t} k1 -> ``kinect``;
    ``intrinsics``: JSON {fx, fy, cx, cy} of that Kinect's colour camera."""
    from stages.core.geometry import as_vf, load_mesh

    frame, ws = Path(frame), Path(ws)
    img = frame / f"{kinect}.color.jpg"
    if not img.is_file():
        raise UsageError(f"{frame}: not a BEHAVE frame folder (no {img.name})")
    person = sorted(frame.glob("person/fit*/person_fit.ply"))
    objects = sorted(p for p in frame.glob("*/fit*/*_fit.ply") if p.parts[-3] != "person")
    if not person or not objects:
        raise UsageError(f"{frame}: needs person/fit*/person_fit.ply and <object>/fit*/<object>_fit.ply "
                         "(BEHAVE fits; test frames ship them)")
    try:
        hv, hf = as_vf(load_mesh(person[-1]))
        ov, of = as_vf(load_mesh(objects[-1]))
    except ValueError as e:
        raise UsageError(str(e)) from None
    if kinect != "k1":
        if calib is None:
            raise UsageError(f"BEHAVE fits are in the k1 frame; --calib JSON {{R, t}} (k1 -> {kinect}) is needed")
        c = json.loads(Path(calib).read_text())
        R, t = np.asarray(c["R"], float).reshape(3, 3), np.asarray(c["t"], float).reshape(3)
        hv, ov = hv @ R.T + t, ov @ R.T + t
    ws.mkdir(parents=True, exist_ok=True)
    w, h = _write_image(img, ws / "input.png")
    K = None
    if intrinsics is not None:
        k = json.loads(Path(intrinsics).read_text())
        K = np.array([[k["fx"], 0, k["cx"]], [0, k["fy"], k["cy"]], [0, 0, 1.0]], float)
    _camera_json(ws, w, h, K, f"behave {kinect} intrinsics")
    _write_mask(frame / f"{kinect}.person_mask.jpg", ws / "masks/human.png")
    _write_mask(frame / f"{kinect}.obj_rend_mask.jpg", ws / "masks/object.png")
    _save_mesh(hv, hf, ws / "gt/human_mesh.ply")
    _save_mesh(ov, of, ws / "gt/object_mesh.ply")
    _finish_meta(ws, {"dataset": "behave", "sample": f"{frame.parent.name}/{frame.name}", "kinect": kinect,
                      "object": objects[-1].parts[-3], "source": str(frame),
                      "pelvis_note": "SMPL-H root unknown without the model: root alignment uses surface centroids"})
    return ws


def _finish_meta(ws: Path, meta: dict) -> None:
    """Add ``contact`` (GT human within 5 cm of the GT object) and write gt/meta.json."""
    from stages.core.geometry import as_vf, contact_vertices, load_mesh

    hv, _ = as_vf(load_mesh(ws / "gt/human_mesh.ply"))
    obj = as_vf(load_mesh(ws / "gt/object_mesh.ply"))
    meta["contact"] = bool(contact_vertices(hv, obj, 0.05).any())
    (ws / "gt/meta.json").write_text(json.dumps(meta, indent=2) + "\n")


def import_sample(dataset: str, sample: Path, ws: Path, force: bool = False, **kw) -> Path:
    """Create workspace ``ws`` from a dataset sample (refuses to overwrite a workspace unless ``force``)."""
    ws = Path(ws)
    if (ws / "input.png").exists() and not force:
        raise UsageError(f"{ws} already holds a workspace; choose another folder or pass --force to overwrite")
    if not Path(sample).is_dir():
        raise UsageError(f"--sample {sample}: not a folder")
    if dataset == "open3dhoi":
        return import_open3dhoi(sample, ws, smplx_dir=kw.get("smplx_dir"))
    if dataset == "behave":
        return import_behave(sample, ws, kinect=kw.get("kinect", "k1"), calib=kw.get("calib"),
                             intrinsics=kw.get("intrinsics"))
    raise UsageError(f"--dataset {dataset}: choose {' | '.join(DATASETS)}")
