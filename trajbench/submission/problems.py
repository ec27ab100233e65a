"""`SubmissionError`: every problem of a submission, each naming its scenario and track."""

from __future__ import annotations

from dataclasses import dataclass

#: problems printed in full in a `SubmissionError` message (the rest are counted)
MAX_SHOWN = 10


@dataclass(frozen=True)
class Problem:
    """One thing the server or scorer would reject; ``track`` is ``"*"`` for a whole scenario."""

    scenario: str
    track: str
    reason: str

    def __str__(self) -> str:
        where = f"scenario {self.scenario}" + ("" if self.track == "*" else f", track {self.track}")
        return f"{where}: {self.reason}"


class SubmissionError(ValueError):
    """A submission (or the store it is built from) that would be rejected.

    ``problems`` lists all of them; the message shows the first `MAX_SHOWN` and the count.
    """

    def __init__(self, source: str, problems: list[Problem], max_shown: int = MAX_SHOWN) -> None:
        self.source = source
        self.problems = list(problems)
        shown = "\n".join(f"  {p}" for p in self.problems[:max_shown])
        more = len(self.problems) - max_shown
        tail = f"\n  ... and {more} more" if more > 0 else ""
        super().__init__(f"{source}: {len(self.problems)} problem(s) would be rejected:\n"
                         f"{shown}{tail}")


def raise_if_any(source: str, problems: list[Problem], max_shown: int = MAX_SHOWN) -> None:
    """Raise `SubmissionError` when `problems` is not empty."""
    if problems:
        raise SubmissionError(source, problems, max_shown)
