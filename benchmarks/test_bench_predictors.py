"""pytest-benchmark suite: every registered predictor, fp32 and bf16.

* ``test_forward_b1``: eval-mode, no-grad forward of one scene (latency).
* ``test_train_step_b16``: forward + loss + backward + Adam step on a batch of 16 scenes.

bf16 is ``torch.autocast("cpu", dtype=torch.bfloat16)`` around forward and loss; weights,
gradients and the optimiser stay fp32. It is only timed where the CPU has bf16 hardware
(avx512_bf16 or amx_bf16, and torch AVX-512 kernels: ``benchkit.hardware``) and skipped
elsewhere; predictors without trainable parameters (constant_velocity) skip the training step.
Inputs and hardware records: ``benchkit.py``, ``conftest.py``. How to run and compare: README,
section Benchmarks.
"""

from __future__ import annotations

import pytest
import torch
from benchkit import BenchBatch, hardware

from trajbench.evaluation.efficiency import parameter_count
from trajbench.registry import PREDICTORS

NAMES = PREDICTORS.names()
PRECISIONS = ("fp32", "bf16")
LR = 1e-4


def _bf16(precision: str) -> bool:
    """Whether to autocast to bf16; skips the benchmark where the CPU has no bf16 hardware."""
    if precision == "fp32":
        return False
    hw = hardware()
    if not hw.bf16:
        pytest.skip(f"bf16 not benchmarked on this CPU: {hw.bf16_reason}")
    return True


def _autocast(bf16: bool) -> torch.autocast:
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16)


def _build(name: str) -> torch.nn.Module:
    torch.manual_seed(0)
    return PREDICTORS.get(name).build()


def _annotate(benchmark, name: str, precision: str, step: str, model: torch.nn.Module,
              data: BenchBatch, threads: int) -> None:
    benchmark.group = f"{step} {name}"
    benchmark.extra_info.update(
        {
            "predictor": name,
            "precision": precision,
            "step": step,
            "batch_size": len(data.sizes),
            "scene_sizes": data.sizes,
            "batch_source": data.source,
            "parameters": parameter_count(model),
            **hardware().info(threads),
        }
    )


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("name", NAMES)
def test_forward_b1(benchmark, bench_batch, bench_threads, bench_rounds, name, precision):
    bf16 = _bf16(precision)
    model = _build(name).eval()
    data = bench_batch(model, 1)
    _annotate(benchmark, name, precision, "forward_b1", model, data, bench_threads)

    def forward() -> None:
        with torch.no_grad(), _autocast(bf16):
            model(data.batch)

    benchmark.pedantic(forward, rounds=5 * bench_rounds, warmup_rounds=1, iterations=1)


@pytest.mark.parametrize("precision", PRECISIONS)
@pytest.mark.parametrize("name", NAMES)
def test_train_step_b16(benchmark, bench_batch, bench_threads, bench_rounds, name, precision):
    bf16 = _bf16(precision)
    model = _build(name).train()
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        pytest.skip(f"{name} has no trainable parameters: no training step to time")
    data = bench_batch(model, 16)
    _annotate(benchmark, name, precision, "train_step_b16", model, data, bench_threads)
    opt = torch.optim.Adam(params, lr=LR)

    def train_step() -> None:
        with _autocast(bf16):
            loss = model.loss(model(data.batch), data.batch)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    benchmark.pedantic(train_step, rounds=bench_rounds, warmup_rounds=1, iterations=1)
