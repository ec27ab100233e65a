"""One torch intra-op thread for a block of tests (restored afterwards).

The suite runs on two pytest-xdist workers on two cores: torch's default of one intra-op thread
per core oversubscribes the machine, which makes training tests several times slower and their
timing erratic. Fixtures wrap their ``yield`` in `one_torch_thread`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


@contextlib.contextmanager
def one_torch_thread() -> Iterator[None]:
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)
