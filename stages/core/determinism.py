"""Bit-reproducible CPU runs: torch's deterministic algorithms for the duration of a stage.

On CPU, the backward of advanced indexing with repeated indices (``vertices[faces]``: the Gaussians'
anchor points, surface samples, Anny's own gathers) accumulates with ``index_put_(accumulate=True)``,
whose multi-threaded kernel adds in whatever order the threads arrive.  Over init-human's ~1300 fit steps
that gave fits differing by up to 3e-5 rad between two runs of the same inputs on 2 threads, which the
optimizer's chaotic contact scenes amplified to centimetres (docs/departures.md, session 8).  With
``torch.use_deterministic_algorithms(True)`` torch takes its sorted, deterministic accumulation instead.
On CUDA the flag would also switch (or warn about) many GPU kernels, so it is only set for CPU runs.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

import torch


@contextmanager
def deterministic_on_cpu(device: str | torch.device = "cpu") -> Iterator[bool]:
    """Within the block, torch's deterministic algorithms are on when ``device`` is a CPU (yields whether
    this block turned them on); the previous setting is restored afterwards."""
    import torch.utils.deterministic as det

    was = torch.are_deterministic_algorithms_enabled()
    turn_on = torch.device(device).type == "cpu" and not was
    fill = det.fill_uninitialized_memory
    if turn_on:
        torch.use_deterministic_algorithms(True, warn_only=True)
        det.fill_uninitialized_memory = False  # NaN-filling every torch.empty only costs time; no result reads it
    try:
        yield turn_on
    finally:
        if turn_on:
            torch.use_deterministic_algorithms(False)
            det.fill_uninitialized_memory = fill
