"""Per-epoch schedules of the training recipe (reference section 4.2): LR, validation, milestones.

Epochs are 0-indexed everywhere (epoch ``e`` is the ``e + 1``-th pass over the data).
"""

from __future__ import annotations

import bisect
from collections.abc import Sequence
from dataclasses import dataclass, field

#: the reference PolylineLR (DGF commit e033ced): milestones and values
REFERENCE_MILESTONES: tuple[float, ...] = (0, 5, 35, 40)
REFERENCE_VALUES: tuple[float, ...] = (5e-5, 5e-4, 3e-4, 1e-4)


@dataclass(frozen=True)
class PolylineLR:
    """Piecewise-linear LR over epoch ``milestones``; the last value is held after the last one.

    Stepped once per epoch: the LR of epoch ``e`` is the interpolation at ``e``. Before the first
    milestone the first value is held.
    """

    milestones: tuple[float, ...] = REFERENCE_MILESTONES
    values: tuple[float, ...] = REFERENCE_VALUES

    def __post_init__(self) -> None:
        object.__setattr__(self, "milestones", tuple(float(m) for m in self.milestones))
        object.__setattr__(self, "values", tuple(float(v) for v in self.values))
        if len(self.milestones) != len(self.values) or not self.milestones:
            raise ValueError("milestones and values must be non-empty and of equal length")
        if any(b <= a for a, b in zip(self.milestones, self.milestones[1:], strict=False)):
            raise ValueError(f"milestones must increase strictly, got {self.milestones}")
        if any(v < 0 for v in self.values):
            raise ValueError("learning rates must be >= 0")

    def __call__(self, epoch: float) -> float:
        ms, vs = self.milestones, self.values
        if epoch <= ms[0]:
            return vs[0]
        if epoch >= ms[-1]:
            return vs[-1]
        i = bisect.bisect_right(ms, epoch) - 1
        frac = (epoch - ms[i]) / (ms[i + 1] - ms[i])
        return vs[i] + frac * (vs[i + 1] - vs[i])

    def to_dict(self) -> dict:
        return {"kind": "polyline", "milestones": list(self.milestones),
                "values": list(self.values)}


@dataclass(frozen=True)
class ValSchedule:
    """Which epochs are validated and which may become "best".

    Epoch ``e`` is validated when ``(e + 1) % every == 0``, or ``e >= dense_after`` (if set), or it
    is the final epoch. Only validated epochs ``e >= best_from`` compete for the best checkpoint;
    when a run is too short for that, the final epoch is eligible anyway.
    """

    every: int = 1
    dense_after: int | None = None
    best_from: int = 0
    name: str = field(default="every", compare=False)

    def __post_init__(self) -> None:
        if self.every < 1:
            raise ValueError("validation interval must be >= 1")

    @classmethod
    def named(cls, name: str, epochs: int) -> ValSchedule:
        """``every`` (every epoch), ``reference`` (DGF train.py) or ``auto`` (every epoch for
        runs under 50 epochs, else the reference schedule)."""
        if name == "auto":
            name = "every" if epochs < 50 else "reference"
        if name == "every":
            return cls(1, None, 0, "every")
        if name == "reference":
            return cls(2, 25, 25, "reference")
        raise ValueError(f"unknown validation schedule {name!r}; use auto, every or reference")

    def validates(self, epoch: int, epochs: int) -> bool:
        last = epoch == epochs - 1
        dense = self.dense_after is not None and epoch >= self.dense_after
        return last or dense or (epoch + 1) % self.every == 0

    def eligible(self, epoch: int, epochs: int) -> bool:
        return epoch >= min(self.best_from, epochs - 1)

    def to_dict(self) -> dict:
        return {"name": self.name, "every": self.every, "dense_after": self.dense_after,
                "best_from": self.best_from}


def milestone_epochs(epochs: int, fractions: Sequence[float] = (0.2, 0.4, 0.6, 0.8)) -> set[int]:
    """Completed-epoch counts at which an ``epoch_XXX.pt`` copy is kept (10/20/30/40 of 50)."""
    return {round(f * epochs) for f in fractions if 0 < round(f * epochs) < epochs}
