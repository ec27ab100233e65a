"""Training engine: run specs and folders (`runs`), data (`data`), schedules (`schedule`),
the training loop (`loop`; its entry point is `trajbench.engine.train`), validation
(`validate`), DDP helpers (`distributed`) and the ``trajbench train`` command (`commands`).

The names below load lazily, so ``trajbench.cli.train`` (imported by every CLI call)
does not pull in torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "RunSpec": "runs", "find_run": "runs", "is_done": "runs", "load_model": "runs",
    "make_spec": "runs", "run_hash": "runs", "PolylineLR": "schedule", "ValSchedule": "schedule",
    "TrainResult": "loop", "train": "loop",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"trajbench.engine.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'trajbench.engine' has no attribute {name!r}")
