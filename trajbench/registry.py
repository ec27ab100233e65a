"""Name-to-factory registries for predictors and datasets, with entry-point discovery.

Built-ins register with a decorator::

    @DATASETS.register("av2", config=Av2Config)
    def av2_adapter(config: Av2Config) -> Av2Adapter: ...

Outside packages register through the entry-point groups ``trajbench.predictors`` and
``trajbench.datasets``. An entry point's value may point at an already registered factory
(importing its module runs the decorator), or at any callable, which is then registered under the
entry point's name. Discovery is lazy: it happens on the first lookup or listing.
"""

from __future__ import annotations

import fnmatch
import importlib
import importlib.metadata
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from trajbench.config_fields import check_fields

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Entry:
    """One registered factory: its name, callable, config class and one-line description."""

    name: str
    factory: Callable[..., Any]
    config: type | None
    description: str
    origin: str
    #: the registry's kind ("predictor", "dataset"): names the flag in messages
    kind: str = ""

    def build(self, config: Any = None, **overrides: Any) -> Any:
        """Call the factory with `config` (or the config class's defaults updated by overrides,
        each checked against its field type first: `trajbench.config_fields.check_fields`)."""
        if self.config is None:
            return self.factory(**overrides)
        if config is None:
            config = self.config(**self.check(overrides))
        elif overrides:
            raise TypeError("give either a config object or keyword overrides, not both")
        return self.factory(config)

    def check(self, overrides: dict[str, Any]) -> dict[str, Any]:
        """`overrides` checked against this entry's config class (names and types)."""
        if self.config is None:
            return dict(overrides)
        flag = "--option" if self.kind == "dataset" else "--set"
        return check_fields(self.config, overrides, flag, f"{self.kind} {self.name}".strip())


class Registry:
    """A named collection of factories; `builtin_modules` are imported on first use."""

    def __init__(self, kind: str, group: str, builtin_modules: tuple[str, ...]) -> None:
        self.kind = kind
        self.group = group
        self._builtin_modules = builtin_modules
        self._entries: dict[str, Entry] = {}
        self._loaded = False
        self.load_errors: dict[str, str] = {}

    def register(
        self, name: str, *, config: type | None = None, description: str | None = None
    ) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
        """Decorator: register `factory` under `name` (its docstring's first line describes it)."""

        def decorate(factory: Callable[..., Any]) -> Callable[..., Any]:
            self.add(name, factory, config=config, description=description)
            return factory

        return decorate

    def add(
        self,
        name: str,
        factory: Callable[..., Any],
        *,
        config: type | None = None,
        description: str | None = None,
        origin: str | None = None,
    ) -> Entry:
        existing = self._entries.get(name)
        if existing is not None and existing.factory is not factory:
            raise ValueError(f"{self.kind} {name!r} is already registered by {existing.origin}")
        text = description or next(iter((factory.__doc__ or "").strip().splitlines()), "")
        entry = Entry(name, factory, config, text.strip(), origin or factory.__module__,
                      self.kind)
        self._entries[name] = entry
        return entry

    def _ensure_loaded(self) -> None:
        if self._loaded:
            return
        self._loaded = True
        for module in self._builtin_modules:
            importlib.import_module(module)
        for ep in importlib.metadata.entry_points(group=self.group):
            try:
                target = ep.load()
            except Exception as exc:  # a broken plugin must not break the whole suite
                self.load_errors[ep.name] = f"{ep.value}: {type(exc).__name__}: {exc}"
                log.warning("could not load %s plugin %r (%s)", self.kind, ep.name, exc)
                continue
            if ep.name in self._entries:
                continue  # importing the module registered it already
            if callable(target):
                self.add(ep.name, target, config=getattr(target, "config_class", None),
                         origin=f"entry point {ep.value}")

    def get(self, name: str) -> Entry:
        self._ensure_loaded()
        try:
            return self._entries[name]
        except KeyError:
            known = ", ".join(sorted(self._entries)) or "none"
            raise KeyError(f"unknown {self.kind} {name!r}; registered: {known}") from None

    def names(self, pattern: str = "*") -> list[str]:
        """Sorted registered names matching a shell-style wildcard, e.g. ``"dgfnet*"``."""
        self._ensure_loaded()
        return sorted(n for n in self._entries if fnmatch.fnmatchcase(n, pattern))

    def __iter__(self) -> Iterator[Entry]:
        return (self._entries[n] for n in self.names())

    def __contains__(self, name: str) -> bool:
        self._ensure_loaded()
        return name in self._entries


PREDICTORS = Registry("predictor", "trajbench.predictors", ("trajbench.predictors",))
DATASETS = Registry("dataset", "trajbench.datasets", ("trajbench.datasets",))


def build_adapter(name: str, options: dict[str, Any] | None = None) -> Any:
    """The dataset adapter ``name`` built with adapter `options`: the one place every command
    and job builds an adapter. An unknown dataset is a KeyError, a bad option a ValueError,
    each naming the dataset."""
    entry = DATASETS.get(name)
    kwargs = dict(options or {})
    try:
        return entry.build(**kwargs) if entry.config is not None else entry.factory(**kwargs)
    except TypeError as exc:
        raise ValueError(f"dataset {name!r}: bad --option ({exc})") from None
