"""pytest-benchmark set-up for ``benchmarks/test_bench_*.py`` (``python -m pytest benchmarks``).

The repository's ``addopts`` carry ``--benchmark-disable`` so that a plain ``python -m pytest``
(``testpaths = ["tests"]``: this folder is never collected) times nothing. Here timing is the
point: when this folder is on the command line, benchmarks are enabled unless
``--benchmark-disable`` is given on the command line itself (then every benchmark runs once,
untimed: a smoke run).

Every saved run states its hardware (`benchkit.hardware`): ``machine_info["trajbench"]`` in the
JSON, and each benchmark's ``extra_info``. Options: ``--bench-rounds`` (timed rounds of a
training step; a batch-1 forward gets 5x as many), ``--bench-threads`` (torch threads, 2).
"""

from __future__ import annotations

import pytest
import torch
from benchkit import BenchBatch, dgfnet_batch, hardware, pipeline_batches


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("trajbench benchmarks")
    group.addoption("--bench-rounds", type=int, default=3,
                    help="timed rounds per batch-16 training step (batch-1 forward: 5x as many)")
    group.addoption("--bench-threads", type=int, default=2, help="torch intra-op threads")


@pytest.hookimpl(tryfirst=True)
def pytest_configure(config: pytest.Config) -> None:
    # runs before pytest-benchmark's own (trylast) pytest_configure reads the options
    if "--benchmark-disable" not in config.invocation_params.args:
        config.option.benchmark_enable = True


def _threads(config: pytest.Config) -> int:
    return int(config.getoption("--bench-threads", 2))


def pytest_report_header(config: pytest.Config) -> str:
    return f"trajbench benchmarks: {hardware().summary()}; threads {_threads(config)}"


def pytest_benchmark_update_machine_info(config: pytest.Config, machine_info: dict) -> None:
    machine_info["trajbench"] = hardware().info(_threads(config))


@pytest.fixture(scope="session")
def bench_threads(pytestconfig: pytest.Config):
    """The benchmark thread count, set for the whole session (restored afterwards)."""
    threads, old = _threads(pytestconfig), torch.get_num_threads()
    torch.set_num_threads(threads)
    yield threads
    torch.set_num_threads(old)


@pytest.fixture(scope="session")
def bench_rounds(pytestconfig: pytest.Config) -> int:
    return int(pytestconfig.getoption("--bench-rounds", 3))


@pytest.fixture(scope="session")
def pipeline_inputs(tmp_path_factory) -> dict[int, BenchBatch]:
    """Batch 1 and batch 16 from the real pipeline (built once, only if a predictor needs it)."""
    return pipeline_batches(tmp_path_factory.mktemp("bench-pipeline"))


@pytest.fixture
def bench_batch(request: pytest.FixtureRequest):
    """``bench_batch(model, batch_size)`` → the `BenchBatch` that predictor is timed on."""
    from trajbench.predictors.dgfnet import DGFNet

    def get(model: torch.nn.Module, batch_size: int) -> BenchBatch:
        if isinstance(model, DGFNet):
            return dgfnet_batch(model.config, batch_size)
        return request.getfixturevalue("pipeline_inputs")[batch_size]

    return get
