"""One torch thread for the predictor tests (as tests/engine and tests/sim use).

The suite runs on two pytest-xdist workers on two cores; with torch's default of one intra-op
thread per core each worker oversubscribes the machine, and the 50-step training tests took
40-90 s each instead of 4-13 s (AMD EPYC, 2 cores). The results do not depend on it: the
parity tests compare at tolerances that hold at any thread count.
"""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session", autouse=True)
def one_thread():
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
