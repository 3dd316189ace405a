"""The CLI frame: caching, staleness, atomic outputs, locking, ingest errors, --help, lazy imports."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from stages.base import FILE, Stage, StageContext, StageResult, UsageError
from tehor_cli.lock import LOCK_NAME, WorkspaceLock
from tehor_cli.manifest import Manifest
from tehor_cli.runner import run_stage
from tehor_cli.workspace import INGEST, IngestParams, resolve_workspace

ROOT = Path(__file__).resolve().parents[1]


# ---- two toy stages: A reads input.png (+ an optional user file) -> a.txt; B reads a.txt -> b.txt
@dataclass
class AParams:
    backend: str = "one"
    word: str = "hello"
    extra: Path | None = field(default=None, metadata=FILE)
    crash: bool = False


def run_a(ctx: StageContext, p: AParams) -> StageResult:
    img = ctx.read_image("input.png")
    text = f"{p.word} {img.shape[0]}x{img.shape[1]} {p.backend}"
    if p.extra is not None:
        text += " " + Path(p.extra).read_text()
    ctx.output("a.txt").write_text(text[: len(text) // 2])  # partial write ...
    if p.crash:
        raise RuntimeError("simulated crash mid-write")
    ctx.output("a.txt").write_text(text)  # ... completed
    return StageResult(backend=p.backend)


STAGE_A = Stage("a", "1", ("input.png",), ("a.txt",), AParams, ("one", "two"), run_a)


@dataclass
class BParams:
    backend: str = "default"


def run_b(ctx: StageContext, p: BParams) -> StageResult:
    ctx.output("b.txt").write_text(ctx.input("a.txt").read_text().upper())
    return StageResult(backend="default")


STAGE_B = Stage("b", "1", ("a.txt",), ("b.txt",), BParams, ("default",), run_b)


@pytest.fixture
def image(tmp_path) -> Path:
    p = tmp_path / "photo.png"
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (40, 60, 3), dtype=np.uint8)).save(p)
    return p


@pytest.fixture
def ws(tmp_path, image) -> Path:
    return resolve_workspace(image, tmp_path / "ws")


def test_ingest_writes_image_camera_and_manifest(ws):
    assert (ws / "input.png").is_file()
    cam = json.loads((ws / "camera.json").read_text())
    assert cam["width"] == 60 and cam["height"] == 40
    assert cam["fx"] == pytest.approx(30 / np.tan(np.radians(30)))
    rec = Manifest(ws).record("ingest")
    assert rec["status"] == "done" and "input.png" in rec["outputs"]
    assert rec["inputs"]["param:source"]["from"] == "outside"


def test_cache_hit_and_misses(ws, tmp_path):
    assert run_stage(STAGE_A, ws, AParams()).ran
    assert not run_stage(STAGE_A, ws, AParams()).ran  # hit
    assert run_stage(STAGE_A, ws, AParams(word="bye")).ran  # param
    assert "bye" in (ws / "a.txt").read_text()
    assert run_stage(STAGE_A, ws, AParams(word="bye", backend="two")).ran  # backend
    plan = run_stage(STAGE_A, ws, AParams(word="bye", backend="one"), dry_run=True).plan
    assert not plan.up_to_date and any("backend" in r for r in plan.reasons)
    run_stage(STAGE_A, ws, AParams(word="bye"))
    extra = tmp_path / "extra.txt"
    extra.write_text("v1")
    assert run_stage(STAGE_A, ws, AParams(word="bye", extra=extra)).ran  # user file added
    assert not run_stage(STAGE_A, ws, AParams(word="bye", extra=extra)).ran
    extra.write_text("v2")  # user file content changed
    assert run_stage(STAGE_A, ws, AParams(word="bye", extra=extra)).ran
    Image.fromarray(np.zeros((40, 60, 3), np.uint8)).save(ws / "input.png")  # input changed
    outcome = run_stage(STAGE_A, ws, AParams(word="bye", extra=extra))
    assert outcome.ran and any("input.png" in r for r in outcome.plan.reasons)
    assert run_stage(STAGE_A, ws, AParams(word="bye", extra=extra), force=True).ran


@dataclass
class AParamsNewer(AParams):  # the same stage's params after a release added an optional parameter
    newer: str | None = None


def test_a_new_unset_param_keeps_existing_records_up_to_date(ws):
    assert run_stage(STAGE_A, ws, AParams()).ran
    assert not run_stage(STAGE_A, ws, AParamsNewer()).ran  # unset: same key, no rerun
    assert run_stage(STAGE_A, ws, AParamsNewer(newer="set")).ran  # set: a new key


def test_downstream_becomes_stale_and_outside_inputs_are_recorded(ws):
    run_stage(STAGE_A, ws, AParams())
    run_stage(STAGE_B, ws, BParams())
    assert Manifest(ws).record("b")["inputs"]["a.txt"]["from"] == "a"
    assert not run_stage(STAGE_B, ws, BParams()).ran
    run_stage(STAGE_A, ws, AParams(word="changed"))
    outcome = run_stage(STAGE_B, ws, BParams())
    assert outcome.ran and (ws / "b.txt").read_text().startswith("CHANGED")
    # another program rewrites a.txt: b runs again and records the input as coming from outside
    (ws / "a.txt").write_text("written by hand")
    assert run_stage(STAGE_B, ws, BParams()).ran
    assert Manifest(ws).record("b")["inputs"]["a.txt"]["from"] == "outside"
    # a modified output makes its own stage stale
    (ws / "b.txt").write_text("tampered")
    plan = run_stage(STAGE_B, ws, BParams(), dry_run=True).plan
    assert any("b.txt modified" in r for r in plan.reasons)


def test_crash_mid_write_keeps_previous_outputs_and_manifest(ws):
    run_stage(STAGE_A, ws, AParams(word="good"))
    before_out = (ws / "a.txt").read_text()
    before_manifest = (ws / "manifest.json").read_text()
    with pytest.raises(RuntimeError):
        run_stage(STAGE_A, ws, AParams(word="bad", crash=True))
    assert (ws / "a.txt").read_text() == before_out
    m = Manifest(ws)
    assert m.record("a") == json.loads(before_manifest)["stages"]["a"]
    assert "simulated crash" in m.failures["a"]["error"]
    assert not list(ws.glob(".tehor-tmp-*"))
    assert not (ws / LOCK_NAME).exists()
    assert not run_stage(STAGE_A, ws, AParams(word="good")).ran  # previous state still valid


def test_hard_kill_mid_write_leaves_previous_state(ws):
    """A process killed (os._exit) while writing outputs: outputs and manifest are the previous ones."""
    run_stage(STAGE_A, ws, AParams(word="good"))
    before = (ws / "manifest.json").read_text(), (ws / "a.txt").read_text()
    code = (
        "import os, sys; sys.path.insert(0, %r); sys.path.insert(0, %r)\n"
        "import test_frame as t\n"
        "from tehor_cli.runner import run_stage\n"
        "def die(ctx, p):\n"
        "    ctx.output('a.txt').write_text('half')\n"
        "    os._exit(9)\n"
        "stage = t.Stage('a', '1', ('input.png',), ('a.txt',), t.AParams, ('one',), die)\n"
        "run_stage(stage, %r, t.AParams(word='other'))\n"
    ) % (str(ROOT), str(ROOT / "tests"), str(ws))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 9, r.stderr
    assert ((ws / "manifest.json").read_text(), (ws / "a.txt").read_text()) == before
    assert (ws / LOCK_NAME).exists()  # the dead process's lock stays behind ...
    assert list(ws.glob(".tehor-tmp-*"))  # ... and so does its half-written temporary folder
    outcome = run_stage(STAGE_A, ws, AParams(word="good"))  # the lock is detected as stale and taken over
    assert not outcome.ran
    run_stage(STAGE_A, ws, AParams(word="again"))  # the next real run cleans the leftovers
    assert not list(ws.glob(".tehor-tmp-*"))


def test_concurrent_run_is_refused_and_stale_lock_reported(ws):
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        (ws / LOCK_NAME).write_text(json.dumps({"pid": holder.pid, "host": os.uname().nodename, "since": 0, "command": "tehor optimize"}))
        with pytest.raises(UsageError, match="in use by process"):
            run_stage(STAGE_A, ws, AParams())
    finally:
        holder.kill()
        holder.wait()
    lock = WorkspaceLock(ws)
    with lock:
        assert lock.stale_report and str(holder.pid) in lock.stale_report
    assert not (ws / LOCK_NAME).exists()


def test_missing_input_names_the_producer(tmp_path, image):
    ws = resolve_workspace(image, tmp_path / "w2")
    with pytest.raises(UsageError, match=r"missing a\.txt"):
        run_stage(STAGE_B, ws, BParams())


@pytest.mark.parametrize(
    "kind, message",
    [
        ("empty", "empty"),
        ("text", "not an image"),
        ("truncated", "corrupt or truncated"),
        ("missing", "no such file"),
    ],
)
def test_bad_images_get_clean_errors(tmp_path, kind, message):
    p = tmp_path / "bad.png"
    if kind == "empty":
        p.write_bytes(b"")
    elif kind == "text":
        p.write_text("hello, I am not a picture")
    elif kind == "truncated":
        Image.fromarray(np.zeros((64, 64, 3), np.uint8) + 77).save(tmp_path / "ok.png")
        p.write_bytes((tmp_path / "ok.png").read_bytes()[:80])
    with pytest.raises(UsageError, match=message):
        resolve_workspace(p, tmp_path / "ws")
    assert not (tmp_path / "ws").exists()  # nothing half-made


def test_huge_image_refused_from_header(tmp_path):
    p = tmp_path / "huge.png"
    Image.new("L", (20000, 12000)).save(p)  # 240 MP of zeros compresses to a small file
    with pytest.raises(UsageError, match="too large"):
        resolve_workspace(p, tmp_path / "ws")


def test_ingest_modes_exif_and_max_size(tmp_path):
    from stages.core.imageio import read_rgb

    # 16-bit gray
    g16 = tmp_path / "g16.png"
    Image.fromarray((np.linspace(0, 65535, 50 * 30).reshape(30, 50)).astype(np.uint16)).save(g16)
    ws = resolve_workspace(g16, tmp_path / "a")
    img = read_rgb(ws / "input.png")
    assert img.shape == (30, 50, 3) and img.max() > 0.95
    # RGBA over white
    rgba = tmp_path / "rgba.png"
    a = np.zeros((10, 10, 4), np.uint8)
    Image.fromarray(a, "RGBA").save(rgba)
    assert read_rgb(resolve_workspace(rgba, tmp_path / "b") / "input.png").min() > 0.99
    # EXIF orientation (6 = rotate 90° CW) and 35 mm focal length, then --max-size
    jpg = tmp_path / "cam.jpg"
    im = Image.fromarray(np.zeros((100, 200, 3), np.uint8))
    exif = Image.Exif()
    exif[0x0112] = 6
    exif.get_ifd(0x8769)[0xA405] = 50
    im.save(jpg, exif=exif)
    ws = resolve_workspace(jpg, tmp_path / "c", max_size=100)
    cam = json.loads((ws / "camera.json").read_text())
    assert (cam["width"], cam["height"]) == (50, 100)
    assert cam["fx"] == pytest.approx(50 / 36 * 100) and "exif" in cam["source"]
    # --focal wins and scales with the resize
    ws = resolve_workspace(jpg, tmp_path / "d", max_size=100, focal=400.0)
    assert json.loads((ws / "camera.json").read_text())["fx"] == pytest.approx(200.0)


def test_ingest_params_roundtrip_through_manifest(ws):
    from tehor_cli.manifest import params_from_dict

    rec = Manifest(ws).record("ingest")
    p = params_from_dict(IngestParams, rec["params"])
    assert isinstance(p.source, Path) and p.max_size == 1024
    assert not run_stage(INGEST, ws, p).ran


# ---- the CLI -----------------------------------------------------------------------------
def test_help_lists_every_subcommand():
    from typer.testing import CliRunner

    from tehor_cli.app import app

    result = CliRunner().invoke(app, ["--help"])
    assert result.exit_code == 0
    for cmd in ("caption", "init-human", "init-object", "inpaint-bg", "optimize", "to-mesh", "evaluate", "run", "status", "demo"):
        assert cmd in result.output, cmd


def test_cli_errors_are_one_line_with_exit_codes(tmp_path):
    from typer.testing import CliRunner

    from tehor_cli.app import app

    runner = CliRunner()
    bad = tmp_path / "notes.txt"
    bad.write_text("not an image")
    r = runner.invoke(app, ["run", str(bad), "-w", str(tmp_path / "ws")])
    assert r.exit_code == 2 and "not an image" in r.output and "Traceback" not in r.output
    r = runner.invoke(app, ["status", str(tmp_path / "nowhere")])
    assert r.exit_code == 2 and "no such file" in r.output
    r = runner.invoke(app, ["run", str(tmp_path), "--until", "nope"])
    assert r.exit_code == 2 and "unknown stage" in r.output


def test_status_table(ws):
    from typer.testing import CliRunner

    from tehor_cli.app import app

    r = CliRunner().invoke(app, ["status", str(ws)])
    assert r.exit_code == 0, r.output
    assert "ingest" in r.output and "done" in r.output and "not run" in r.output


def test_import_tehor_cli_is_light():
    code = (
        "import sys, tehor_cli, tehor_cli.app\n"
        "heavy = [m for m in ('diffusers', 'transformers', 'gsplat', 'smplx', 'mediapipe') if m in sys.modules]\n"
        "print(','.join(heavy))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "", f"import tehor_cli imported {r.stdout.strip()}"


@pytest.mark.parametrize(
    "cmd", ["caption", "init-human", "init-object", "inpaint-bg", "optimize", "to-mesh", "evaluate", "run", "status", "demo"]
)
def test_every_subcommand_help_exits_zero(cmd):
    from typer.testing import CliRunner

    from tehor_cli.app import app

    r = CliRunner().invoke(app, [cmd, "--help"])
    assert r.exit_code == 0, r.output
    assert "Usage" in r.output and "internal error" not in r.output
