"""One torch thread for the predictor tests (`torch_threads`, as tests/engine and tests/sim).

Oversubscribed, the 50-step training tests took 40-90 s each instead of 4-13 s (AMD EPYC, 2
cores). The results do not depend on it: the parity tests hold at any thread count.
"""

from __future__ import annotations

import pytest
from torch_threads import one_torch_thread


@pytest.fixture(scope="session", autouse=True)
def one_thread():
    with one_torch_thread():
        yield
