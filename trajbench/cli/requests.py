"""Requests ↔ argv: the one place a typed engine request becomes a command line and back.

``to_argv(request)`` is what ``reproduce --plan`` prints (after ``trajbench``) and what a
cluster runs; ``from_argv(argv)`` parses such a line with the real ``trajbench`` parser.
``from_argv(to_argv(r)) == r`` for every `TrainRequest` and `EvalRequest` (tested).
"""

from __future__ import annotations

import shlex

from trajbench.cli.evaluate import eval_argv
from trajbench.cli.train import train_argv
from trajbench.engine.requests import EvalRequest, TrainRequest


def to_argv(request: TrainRequest | EvalRequest) -> list[str]:
    """``trajbench`` arguments (without the program name) that run `request`."""
    if isinstance(request, TrainRequest):
        return train_argv(request)
    if isinstance(request, EvalRequest):
        return eval_argv(request)
    raise TypeError(f"not an engine request: {type(request).__name__}")


def from_argv(argv: list[str]) -> TrainRequest | EvalRequest:
    """The request of a ``trajbench train`` / ``eval`` command line (without the program)."""
    from trajbench.cli import build_parser

    args = build_parser().parse_args(argv)
    to_request = getattr(args, "to_request", None)
    if to_request is None:
        raise ValueError(f"trajbench {argv[0] if argv else ''}: not a train or eval command")
    request: TrainRequest | EvalRequest = to_request(args)
    return request


def command_line(request: TrainRequest | EvalRequest) -> str:
    """The shell command of `request` (``trajbench ...``, quoted for a POSIX shell)."""
    return "trajbench " + shlex.join(to_argv(request))
