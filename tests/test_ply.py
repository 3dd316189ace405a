"""3DGS PLY round trip and header/format errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from stages.base import UsageError
from stages.core.gaussians import Gaussians
from stages.core.ply import PlyFormatError, ply_property_names, read_ply, write_ply
from stages.core.render.scenes import random_scene


def _assert_close(a: Gaussians, b: Gaussians):
    for name, t in a.tensors().items():
        assert torch.allclose(t.float(), getattr(b, name).float(), atol=1e-6, rtol=1e-6), name


@pytest.mark.parametrize("k", [0, 3, 15])
def test_round_trip(tmp_path, k):
    g = random_scene(57, seed=k, dtype=torch.float32)
    if k:
        g.sh_rest = torch.randn(57, k, 3)
    path = write_ply(tmp_path / "g.ply", g)
    back = read_ply(path)
    _assert_close(g, back)
    assert (back.sh_rest is None) == (k == 0)


def test_standard_layout_header_and_bytes(tmp_path):
    g = random_scene(3, seed=1, dtype=torch.float32)
    g.sh_rest = torch.arange(3 * 3 * 3, dtype=torch.float32).reshape(3, 3, 3)
    path = write_ply(tmp_path / "g.ply", g)
    raw = path.read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    lines = head.decode().splitlines()
    assert lines[:3] == ["ply", "format binary_little_endian 1.0", "element vertex 3"]
    props = [ln.split()[2] for ln in lines if ln.startswith("property float")]
    assert props == ply_property_names(3)
    assert props[:9] == ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    assert props[-8:] == ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    vals = np.frombuffer(body, dtype="<f4").reshape(3, len(props))
    assert np.allclose(vals[:, :3], g.means.numpy())
    # channel-major f_rest: f_rest[c*K + k] = sh_rest[:, k, c]
    assert np.allclose(vals[0, 9:18], g.sh_rest[0].T.reshape(-1).numpy())
    assert np.allclose(vals[:, props.index("opacity")], g.opacity_logits.numpy())


def test_reads_double_big_endian_reordered_with_extras(tmp_path):
    g = random_scene(4, seed=2, dtype=torch.float64)
    names = ["rot_0", "rot_1", "rot_2", "rot_3", "x", "y", "z", "red", "f_dc_0", "f_dc_1", "f_dc_2",
             "opacity", "scale_0", "scale_1", "scale_2"]
    cols = {
        "x": g.means[:, 0], "y": g.means[:, 1], "z": g.means[:, 2], "red": torch.zeros(4, dtype=torch.float64),
        "opacity": g.opacity_logits,
        **{f"rot_{i}": g.quats[:, i] for i in range(4)},
        **{f"scale_{i}": g.log_scales[:, i] for i in range(3)},
        **{f"f_dc_{i}": (g.rgb[:, i] - 0.5) / 0.28209479177387814 for i in range(3)},
    }
    arr = np.zeros(4, dtype=[(n, ">f8") for n in names])
    for n in names:
        arr[n] = cols[n].numpy()
    header = "ply\nformat binary_big_endian 1.0\ncomment made by a test\nelement vertex 4\n"
    header += "".join(f"property double {n}\n" for n in names) + "end_header\n"
    (tmp_path / "b.ply").write_bytes(header.encode() + arr.tobytes())
    _assert_close(g, read_ply(tmp_path / "b.ply", dtype=torch.float64))


def test_empty_round_trip(tmp_path):
    back = read_ply(write_ply(tmp_path / "e.ply", Gaussians.empty()))
    assert len(back) == 0 and back.means.shape == (0, 3)


def test_bad_files_raise_one_line_usage_errors(tmp_path):
    (tmp_path / "txt.ply").write_text("hello\n")
    (tmp_path / "ascii.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nend_header\n")
    (tmp_path / "mesh.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 0\nproperty float x\nend_header\n")
    good = write_ply(tmp_path / "good.ply", random_scene(5, dtype=torch.float32)).read_bytes()
    (tmp_path / "short.ply").write_bytes(good[:-10])
    for name, msg in [("txt", "magic"), ("ascii", "binary"), ("mesh", "missing properties"), ("short", "truncated"),
                      ("absent", "no such")]:
        with pytest.raises(PlyFormatError, match=msg) as e:
            read_ply(tmp_path / f"{name}.ply")
        assert isinstance(e.value, UsageError) and isinstance(e.value, ValueError)
        assert "\n" not in str(e.value)


def test_nan_in_file_rejected(tmp_path):
    g = random_scene(3, dtype=torch.float32)
    g.means[1, 0] = float("nan")
    write_ply(tmp_path / "nan.ply", g)
    with pytest.raises(PlyFormatError, match="NaN"):
        read_ply(tmp_path / "nan.ply")


def test_external_ply_reader_parses_it(tmp_path):
    trimesh = pytest.importorskip("trimesh")
    g = random_scene(20, seed=4, dtype=torch.float32)
    cloud = trimesh.load(write_ply(tmp_path / "g.ply", g), process=False)
    assert np.allclose(np.asarray(cloud.vertices), g.means.numpy(), atol=1e-6)
