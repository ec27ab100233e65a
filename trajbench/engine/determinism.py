"""``--deterministic``: torch's deterministic-algorithm flags for one run (train or eval).

`set_deterministic(True)` turns on

* ``torch.use_deterministic_algorithms(True)``: ops with a deterministic implementation use it,
  ops without one **raise** a RuntimeError that names the op;
* ``torch.backends.cudnn.deterministic = True`` and ``cudnn.benchmark = False``: cuDNN picks
  fixed (deterministic) convolution algorithms instead of timing the fastest;
* ``CUBLAS_WORKSPACE_CONFIG=:4096:8`` in ``os.environ`` when it is unset (cuBLAS needs a fixed
  workspace to give the same sums on CUDA >= 10.2; it is read when the first cuBLAS handle is
  made, so this is called before anything touches CUDA).

What it costs: on CUDA, the backward passes of ``index_add`` / ``scatter_add`` /
``index_put(accumulate=True)`` run without atomic adds, in slower deterministic kernels
(LaneGCN aggregates its graph with ``index_add``; the backward of an indexing ``x[idx]``, as
in DGFNet's size classes, is an accumulating ``index_put``); cuDNN may pick slower
convolutions, and an op that has no deterministic CUDA kernel stops the run with an error
instead of running. On the CPU it changes little: trajbench's CPU path is already
bit-deterministic at a fixed thread count (``--threads``), and that is where the exact-resume
promise (a killed and resumed run gives the same weights as an uninterrupted one) holds. The
flag is a runtime choice: it is recorded in ``config.json``'s ``runtime`` block and never enters
the run id.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

#: the cuBLAS workspace setting torch asks for in deterministic mode
CUBLAS_WORKSPACE = ":4096:8"
CUBLAS_VARIABLE = "CUBLAS_WORKSPACE_CONFIG"


@dataclass(frozen=True)
class DeterminismState:
    """The flags `set_deterministic` changes, as they were (`restore` puts them back; the
    environment variable stays, it is harmless)."""

    algorithms: bool
    warn_only: bool
    cudnn_deterministic: bool
    cudnn_benchmark: bool

    @classmethod
    def current(cls) -> DeterminismState:
        return cls(torch.are_deterministic_algorithms_enabled(),
                   torch.is_deterministic_algorithms_warn_only_enabled(),
                   bool(torch.backends.cudnn.deterministic), bool(torch.backends.cudnn.benchmark))

    def restore(self) -> None:
        torch.use_deterministic_algorithms(self.algorithms, warn_only=self.warn_only)
        torch.backends.cudnn.deterministic = self.cudnn_deterministic
        torch.backends.cudnn.benchmark = self.cudnn_benchmark


def set_deterministic(enabled: bool = True) -> DeterminismState:
    """Turn the deterministic-algorithm flags on (or off); returns the flags as they were."""
    previous = DeterminismState.current()
    if enabled:
        os.environ.setdefault(CUBLAS_VARIABLE, CUBLAS_WORKSPACE)
    torch.use_deterministic_algorithms(enabled)
    torch.backends.cudnn.deterministic = enabled
    if enabled:
        torch.backends.cudnn.benchmark = False
    return previous
