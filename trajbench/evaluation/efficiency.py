"""Model cost: parameter counts and forward latency, for the efficiency table and benchmarks.

Latency is the median wall time of a no-grad, eval-mode forward pass over given batches, after
warm-up passes, with ``torch`` limited to ``threads`` intra-op threads. On a shared machine only
ratios measured in one process are comparable; absolute figures move by tens of percent.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from torch import nn


def parameter_count(model: nn.Module) -> int:
    """Number of parameters (trainable or not) of `model`."""
    return sum(p.numel() for p in model.parameters())


@dataclass(frozen=True)
class Latency:
    """Forward-pass wall times in seconds over all timed passes."""

    median_s: float
    min_s: float
    passes: int


def forward_latency(
    model: nn.Module,
    batches: Sequence[TensorDict],
    repeats: int = 10,
    warmup: int = 2,
    threads: int | None = None,
) -> Latency:
    """Time ``model(batch)`` (eval mode, no grad) `repeats` times per batch after `warmup` passes
    over the first batch. The model's training flag and the thread count are restored."""
    if not batches:
        raise ValueError("forward_latency needs at least one batch")
    was_training, old_threads = model.training, torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    model.eval()
    times: list[float] = []
    try:
        with torch.no_grad():
            for _ in range(warmup):
                model(batches[0])
            for batch in batches:
                for _ in range(repeats):
                    start = time.perf_counter()
                    model(batch)
                    times.append(time.perf_counter() - start)
    finally:
        model.train(was_training)
        torch.set_num_threads(old_threads)
    return Latency(statistics.median(times), min(times), len(times))
