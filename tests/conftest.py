"""Test configuration: caches inside the project's ignored .cache/, one Anny build per session."""

from __future__ import annotations

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
for var, sub in {
    "ANNY_CACHE_DIR": "anny",
    "WARP_CACHE_PATH": "warp",
    "HF_HOME": "hf",
    "MPLCONFIGDIR": "mpl",
    "TEHOR_CACHE_DIR": "tehor",
}.items():
    os.environ.setdefault(var, str(ROOT / ".cache" / sub))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch is imported; see tehor_cli/__init__.py
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import pytest  # noqa: E402


@pytest.fixture
def stage_ctx(tmp_path):
    """A StageContext over an empty workspace in tmp_path (outputs go to tmp_path/'out')."""
    from stages.base import StageContext

    ws = tmp_path / "ws"
    ws.mkdir()
    out = tmp_path / "out"
    out.mkdir()
    return StageContext(ws=ws, out=out, stage="test")


@pytest.fixture(scope="session")
def bench_module():
    """``bench_module(name)``: bench/<name>.py imported as a module (bench/ is scripts, not a package)."""
    import importlib.util

    def load(name: str):
        spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / "bench" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod

    return load
