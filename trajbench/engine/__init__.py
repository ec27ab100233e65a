"""Training and evaluation engine.

The API is two functions on typed requests (`trajbench.engine.requests`):
``train(TrainRequest)`` and ``evaluate(EvalRequest)`` (`trajbench.engine.api`). Below them: run
specs and folders (`runs`), data preparation and batch orders (`data`), schedules
(`schedule`), the training loop on a resolved `RunSpec` (`loop.train_run`), validation
(`validate`), prediction into stores (`predict`) and DDP helpers (`distributed`).

The names below load lazily, so importing the requests (as the CLI does for every command)
does not pull in torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "TrainRequest": "requests", "EvalRequest": "requests",
    "train": "api", "evaluate": "api", "resolve_train": "api",
    "RunSpec": "runs", "RunInfo": "runs", "CheckpointError": "runs", "find_run": "runs",
    "is_done": "runs",
    "load_model": "runs", "make_spec": "runs", "run_hash": "runs",
    "PolylineLR": "schedule", "ValSchedule": "schedule",
    "TrainResult": "loop", "train_run": "loop", "EvalResult": "predict",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"trajbench.engine.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'trajbench.engine' has no attribute {name!r}")
