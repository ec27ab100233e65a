"""The contract every dataset adapter fulfils: list a split's scenario files, load one as a `Scene`,
and tell which scenario a file holds (`scenario_id`, `find`).

Adapters live in ``datasets/`` (installed as ``trajbench.datasets``) and register a factory in
``trajbench.registry.DATASETS``. ``load`` raises `trajbench.scene.SceneError` naming the file for
any bad input; callers such as ``trajbench preprocess`` count and skip those.
"""

from __future__ import annotations

import abc
import hashlib
import inspect
from pathlib import Path

from trajbench.scene import Scene, SceneError


class DatasetConfigError(Exception):
    """A problem with the dataset set-up (e.g. a missing or broken map), not with one scene.

    ``preprocess`` stops on it instead of skipping every scene it affects.
    """


class ScenarioNotFoundError(KeyError):
    """A scenario id missing from a dataset split (or a prediction store); the message names
    both. Prints as its message, not as a quoted key."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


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

    def handles(self, path: Path) -> bool:
        """Whether `path` looks like one of this adapter's scenario files (by its name alone;
        ``trajbench inspect`` asks the registered adapters in turn). Default: no."""
        return False

    def input_files(self, path: Path) -> list[Path]:
        """The files whose content the features of scenario `path` are read from (their sizes
        and modification times key the feature cache, `trajbench.data.preprocess`). Default:
        `path` itself; an adapter that reads a per-scenario sidecar (AV2's map JSON) adds it.
        Files shared by many scenarios (AV1's city maps) are not listed: the adapter's options
        (`fingerprint`) name them."""
        return [Path(path)]

    def scenario_id(self, path: Path, split: str | None = None) -> str:
        """The scenario id the file `path` holds: ``load(path, split).meta.scenario_id``.

        Adapters whose file names carry the id override this to read nothing. The default loads
        the scene, so it needs `split` and raises `SceneError` for an unusable file.
        """
        if split is None:
            raise TypeError(f"{type(self).__name__}.scenario_id loads the scene and needs the "
                            f"split of {path}")
        return self.load(Path(path), split).meta.scenario_id

    def find(self, root: Path, split: str, scenario_id: str) -> Path:
        """The file of `scenario_id` among ``scenario_files(root, split)``.

        Raises `ScenarioNotFoundError` (a ``KeyError``) naming the dataset, ``root/split`` and
        the id when no file holds it. Files the default `scenario_id` cannot read are skipped
        (and counted in the message).
        """
        files = self.scenario_files(Path(root), split)
        unreadable: list[str] = []
        for path in files:
            try:
                if self.scenario_id(Path(path), split) == scenario_id:
                    return Path(path)
            except SceneError as exc:
                unreadable.append(str(exc))
        hint = f"; {len(unreadable)} unreadable, e.g. {unreadable[0]}" if unreadable else ""
        name = self.name or type(self).__name__
        raise ScenarioNotFoundError(
            f"scenario {scenario_id!r} not found in dataset {name} at {Path(root) / split} "
            f"({len(files)} scenario files{hint})")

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
