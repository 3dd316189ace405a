"""Bit-reproducible CPU stages: torch's deterministic algorithms while a stage runs (stages.core.determinism)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image

from stages.base import Stage, StageContext, StageResult
from stages.core.determinism import deterministic_on_cpu
from tehor_cli.runner import run_stage
from tehor_cli.workspace import resolve_workspace


def _gather_grad(v, idx, w):
    v.grad = None
    (v[idx] * w).sum().backward()  # backward: index_put_(accumulate=True) over repeated indices
    return v.grad.clone()


def test_repeated_index_backward_is_bit_identical_inside_the_block():
    g = torch.Generator().manual_seed(0)
    idx = torch.randint(0, 2000, (400_000,), generator=g)
    v, w = torch.randn(2000, 3, generator=g, requires_grad=True), torch.randn(400_000, 3, generator=g)
    with deterministic_on_cpu("cpu") as on:
        assert on and torch.are_deterministic_algorithms_enabled()
        ref = _gather_grad(v, idx, w)
        # without the block, on 2+ threads, every one of these differed from the first (2 cores, torch 2.13)
        assert all(torch.equal(_gather_grad(v, idx, w), ref) for _ in range(5))
    assert not torch.are_deterministic_algorithms_enabled()  # restored
    torch.testing.assert_close(_gather_grad(v, idx, w), ref, rtol=1e-4, atol=1e-4)  # the same up to summation order


def test_not_turned_on_for_cuda_nor_turned_off_when_already_on():
    with deterministic_on_cpu("cuda") as on:
        assert not on and not torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        with deterministic_on_cpu("cpu") as on:
            assert not on
        assert torch.are_deterministic_algorithms_enabled()  # the caller's setting survives
    finally:
        torch.use_deterministic_algorithms(False)


@dataclass
class _Params:
    backend: str = "default"


def _record_flag(ctx: StageContext, p: _Params) -> StageResult:
    ctx.output("flag.txt").write_text(str(torch.are_deterministic_algorithms_enabled()))
    return StageResult(backend="default")


def test_the_runner_runs_cpu_stages_deterministically(tmp_path):
    image = tmp_path / "photo.png"
    Image.fromarray(np.zeros((8, 8, 3), dtype=np.uint8)).save(image)
    ws = resolve_workspace(image, tmp_path / "ws")
    stage = Stage("flag", "1", ("input.png",), ("flag.txt",), _Params, ("default",), _record_flag)
    run_stage(stage, ws, _Params(), device="cpu")
    assert (ws / "flag.txt").read_text() == "True"
    assert not torch.are_deterministic_algorithms_enabled()
    run_stage(stage, ws, _Params(), device="cuda", force=True)  # a CUDA run keeps torch's defaults
    assert (ws / "flag.txt").read_text() == "False"
