"""Parameter counts and the latency helper's bookkeeping (no timing assertions)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from trajbench.evaluation.efficiency import forward_latency, parameter_count


class CountingModel(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.linear = nn.Linear(3, 4)
        self.calls: list[tuple[bool, bool]] = []

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.calls.append((self.training, torch.is_grad_enabled()))
        return self.linear(x)


def test_parameter_count():
    assert parameter_count(nn.Linear(3, 4)) == 16
    assert parameter_count(nn.Sequential()) == 0


def test_forward_latency_runs_eval_no_grad_and_restores_state():
    model = CountingModel().train()
    threads = torch.get_num_threads()
    lat = forward_latency(model, [torch.zeros(1, 3), torch.zeros(2, 3)], repeats=3, warmup=2,
                          threads=1)
    assert lat.passes == 6 and len(model.calls) == 8
    assert set(model.calls) == {(False, False)}
    assert 0 < lat.min_s <= lat.median_s
    assert model.training and torch.get_num_threads() == threads


def test_forward_latency_needs_a_batch():
    with pytest.raises(ValueError, match="at least one batch"):
        forward_latency(CountingModel(), [])
