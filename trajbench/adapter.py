"""The contract every dataset adapter fulfils: list a split's scenario files, load one as a `Scene`.

Adapters live in ``datasets/`` (installed as ``trajbench.datasets``) and register a factory in
``trajbench.registry.DATASETS``. ``load`` raises `trajbench.scene.SceneError` naming the file for
any bad input; callers such as ``trajbench preprocess`` count and skip those.
"""

from __future__ import annotations

import abc
import hashlib
import inspect
from pathlib import Path

from trajbench.scene import Scene


class DatasetConfigError(Exception):
    """A problem with the dataset set-up (e.g. a missing or broken map), not with one scene.

    ``preprocess`` stops on it instead of skipping every scene it affects.
    """


class DatasetAdapter(abc.ABC):
    """Reads one dataset format into validated `Scene`s (city frame)."""

    #: registry name, e.g. ``"av2"``
    name: str = ""
    #: steps in the observation window and in the future (train/val)
    observed_steps: int = 0
    future_steps: int = 0

    @abc.abstractmethod
    def scenario_files(self, root: Path, split: str) -> list[Path]:
        """Sorted paths that each identify one scenario of `split` under `root`."""

    @abc.abstractmethod
    def load(self, path: Path, split: str) -> Scene:
        """Load one scenario; raise `SceneError` naming `path` when it is unusable."""

    def data_format(self, root: Path, split: str) -> str:
        """The file format (and so the feature preset) of `root`/`split`: "av2" or "av1"."""
        return self.name

    def fingerprint(self) -> str:
        """A string that changes whenever this adapter's output for the same file would change.

        Default: the class path and a hash of the source files of the adapter's class hierarchy
        (and of the modules listed in `fingerprint_modules`).
        """
        h = hashlib.sha256()
        sources = {inspect.getsourcefile(c) for c in type(self).__mro__ if c.__module__ not in (
            "builtins", "abc")}
        sources.update(inspect.getsourcefile(m) for m in self.fingerprint_modules())
        for path in sorted(p for p in sources if p):
            h.update(Path(path).read_bytes())
        return f"{type(self).__module__}.{type(self).__qualname__}@{h.hexdigest()[:12]}"

    def fingerprint_modules(self) -> tuple:
        """Extra modules whose source shapes this adapter's output (for `fingerprint`)."""
        return ()
