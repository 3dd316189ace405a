"""`tehor caption` on the command line: ingest + caption, exit codes, batch rules."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

typer_testing = pytest.importorskip("typer.testing")


@pytest.fixture
def images(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rng = np.random.default_rng(1)
    for name in ("a.jpg", "b.jpg"):
        Image.fromarray((rng.random((40, 52, 3)) * 255).astype(np.uint8)).save(tmp_path / name)
    return tmp_path


def _invoke(*args):
    from tehor_cli.app import app

    return typer_testing.CliRunner().invoke(app, list(args))


def test_caption_image_creates_workspace(images):
    r = _invoke("caption", "a.jpg", "--object", "Box", "--description", "A man is seated on a small box",
                "--contact", "hips, both feet", "--relation-matcher", "rules")
    assert r.exit_code == 0, r.output
    cap = json.loads((images / "a" / "caption.json").read_text())
    assert cap["object"] == "box" and cap["contact"] == ["hips", "left foot", "right foot"]
    assert (images / "a" / "input.png").is_file()
    manifest = json.loads((images / "a" / "manifest.json").read_text())
    assert manifest["stages"]["caption"]["backend"] == "manual"
    again = _invoke("caption", "a", "--object", "Box", "--description", "A man is seated on a small box",
                    "--contact", "hips, both feet", "--relation-matcher", "rules")
    assert again.exit_code == 0 and "up to date" in again.output


def test_bad_contact_exits_2_with_one_line(images):
    r = _invoke("caption", "a.jpg", "--object", "x", "--description", "y", "--contact", "wings")
    assert r.exit_code == 2
    assert "'wings' not a body part" in r.output and "Traceback" not in r.output


def test_batch_rejects_typed_fields(images):
    r = _invoke("caption", "a.jpg", "b.jpg", "--object", "x", "--description", "y")
    assert r.exit_code == 2 and "describe one image" in r.output


def test_batch_reports_each_failure(images):
    r = _invoke("caption", "a.jpg", "b.jpg", "--backend", "openai", "--base-url", "http://127.0.0.1:9/v1",
                "--retries", "0", "--timeout", "0.5")
    assert r.exit_code == 1
    assert "[1/2]" in r.output and "[2/2]" in r.output and "failed for 2 of 2" in r.output


def test_dry_run_creates_nothing(images):
    r = _invoke("caption", "a.jpg", "--dry-run", "--object", "x", "--description", "y")
    assert r.exit_code == 0 and "would run" in r.output
    assert not (images / "a").exists()
