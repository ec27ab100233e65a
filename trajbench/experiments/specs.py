"""Table specs: what a paper table is made of (``leaderboards/<name>.toml``), and how big a run.

A **table spec** names its rows (registry names plus config overrides), the split, the metrics
and, per row, the key of the published numbers (``leaderboards/published.toml``) it is compared
against. Its ``kind`` names a `trajbench.experiments.kinds.TableKind` (``rows``, ``ensemble``,
``hard_samples``, ``efficiency``), which decides how finished jobs fill the rows. A `Scale` says
how many epochs and how much data; `trajbench.experiments.jobs.plan` turns a spec, a data source
and a scale into jobs.
"""

from __future__ import annotations

import importlib.resources
import os
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any


#: the folder with the table specs and ``published.toml`` (a source checkout's ``leaderboards/``)
def _leaderboards() -> Path:
    """``$TRAJBENCH_LEADERBOARDS``, else the package data of ``trajbench.leaderboards`` (the
    source checkout's ``leaderboards/`` in an editable install, site-packages in a wheel)."""
    if os.environ.get("TRAJBENCH_LEADERBOARDS"):
        return Path(os.environ["TRAJBENCH_LEADERBOARDS"])
    return Path(str(importlib.resources.files("trajbench.leaderboards")))


LEADERBOARDS = _leaderboards()


@dataclass(frozen=True)
class Scale:
    """How big a reproduction is: epochs, batch, and how much data.

    ``synthetic_train`` / ``synthetic_val`` are the scene counts generated for the synthetic
    dataset; ``limit_train`` / ``limit_val`` cap real datasets (None: the whole split);
    ``synthetic_options`` are adapter options for the synthetic data (a smaller map radius gives
    fewer lane segments and faster smoke runs). ``lr_milestones`` / ``lr_values`` replace the
    polyline schedule's epochs and values; without them, ``compressed_reference`` gives the
    reference schedule's shape (warm-up 5e-5 → 5e-4, decay to 3e-4, then 1e-4) with its
    milestones scaled by ``epochs / 50``, and otherwise the reference schedule itself is used.
    ``note`` says what a run of this scale can and cannot show (written into results files).
    ``precision`` is what `reproduce` runs when no ``--precision`` is given: ``auto`` (bf16
    where it pays: CUDA, AMX-BF16 CPUs; `trajbench.precision.resolve`) buys steps at the scales
    that train on a CPU budget; a table run in its scale's precision has the plain file name.
    """

    name: str
    epochs: int
    batch_size: int = 16
    synthetic_train: int = 256
    synthetic_val: int = 64
    limit_train: int | None = None
    limit_val: int | None = None
    synthetic_options: dict[str, Any] = field(default_factory=dict)
    lr_milestones: tuple[float, ...] | None = None
    lr_values: tuple[float, ...] | None = None
    compressed_reference: bool = False
    comparable_with_paper: bool = False
    note: str = ""
    precision: str = "fp32"

    def with_(self, **overrides: Any) -> Scale:
        return replace(self, **{k: v for k, v in overrides.items() if v is not None})

    def lr_schedule(self) -> tuple[tuple[float, ...] | None, tuple[float, ...] | None]:
        """``(milestones, values)`` of this scale's polyline LR (None, None: the reference)."""
        from trajbench.engine.schedule import REFERENCE_MILESTONES, REFERENCE_VALUES

        if self.lr_milestones is not None or not self.compressed_reference:
            return self.lr_milestones, self.lr_values
        factor = self.epochs / REFERENCE_EPOCHS
        return tuple(m * factor for m in REFERENCE_MILESTONES), tuple(REFERENCE_VALUES)

    def describe_lr(self) -> str:
        """The schedule in words, for results headers."""
        from trajbench.engine.schedule import REFERENCE_MILESTONES, REFERENCE_VALUES

        milestones, values = self.lr_schedule()
        if milestones is None or values is None:
            milestones, values = REFERENCE_MILESTONES, REFERENCE_VALUES
        points = ", ".join(f"{v:g} at epoch {m:g}" for m, v in zip(milestones, values,
                                                                   strict=True))
        return f"polyline per epoch (epochs from 0): {points}, last value held"


#: epochs of the reference recipe (its milestones are in these epochs)
REFERENCE_EPOCHS = 50

SMOKE_NOTE = ("Smoke size (128 train scenes in batches of 4: 32 optimiser steps an epoch, 192 a "
              "row, with the reference warm-up compressed to 6 epochs) shows that every row runs "
              "the protocol and learns (val minFDE6 first → last epoch); it cannot rank the rows "
              "or beat the constant-velocity floor, which takes DGFNet several hundred steps at "
              "batch 16: use the `small` scale to compare rows.")

SMALL_NOTE = ("Small size (2,048 train scenes, 128 optimiser steps an epoch, 640 a row, map radius "
              "20 m) compares the rows on synthetic data; it is not the paper's protocol. Which "
              "differences its seeds and 256 val scenes resolve is in the Δ column and the "
              "lines under the table; with one seed per row the intervals leave out seed noise, "
              "and a ranking can change with the seed or the CPU kind.")

SCALES = {
    # smoke: minutes on 2 CPU cores; the reference shape (warm-up 5e-5 → 5e-4, decay) compressed
    # to 6 epochs. A small batch buys steps (DGFNet has no batch statistics): Agent-Base, 6 epochs,
    # fp32 on an AMD EPYC (issue 13): 256 scenes x batch 16 (96 steps) 169 s, val minFDE6 improved
    # 1.99x; 192 x batch 8 (144 steps) 123 s, 2.41x; 128 x batch 4 (192 steps) 89 s, 2.63x
    "smoke": Scale(
        "smoke", epochs=6, batch_size=4, synthetic_train=128, synthetic_val=64, limit_train=128,
        limit_val=64,
        synthetic_options={"map_radius": 20.0}, compressed_reference=True, note=SMOKE_NOTE,
        precision="auto",
    ),
    # small: the reference shape with a 2-epoch warm-up (the measured recipe that passes the
    # constant-velocity floor after about 400 steps, issue 13), plateau point, decay to 1e-4
    "small": Scale(
        "small", epochs=5, synthetic_train=2048, synthetic_val=256, limit_train=20000,
        limit_val=4000, synthetic_options={"map_radius": 20.0}, lr_milestones=(0, 2, 3, 4),
        lr_values=(5e-5, 5e-4, 3e-4, 1e-4), note=SMALL_NOTE, precision="auto",
    ),
    "paper": Scale("paper", epochs=50, synthetic_train=20000, synthetic_val=4000,
                   comparable_with_paper=True),
}


@dataclass(frozen=True)
class Row:
    """One table row: a registry name with config overrides and its published numbers' key."""

    label: str
    predictor: str
    overrides: dict[str, Any] = field(default_factory=dict)
    published: str | None = None
    ensemble: bool = False
    #: ensemble tables: ``"best"`` / ``"worst"`` shows the one member seed with the lowest /
    #: highest value of the table's first metric (`MEMBER_CHOICES`)
    member: str | None = None


#: what a row's ``member`` may pick out of an ensemble's seeds
MEMBER_CHOICES = ("best", "worst")


@dataclass(frozen=True)
class EnsembleKnobs:
    """An ensemble table's study of its own knobs, from the member stores (no retraining).

    ``member_counts``: ensembles of every subset of that many seeds (1 = each member alone);
    ``inits``: K-means initialisations (`trajbench.ensemble`: ``kmeans++`` with ``seed``,
    ``reference`` = the modes of the subset's member with the lowest brier-minFDE6)."""

    member_counts: tuple[int, ...] = (1, 2, 3, 5)
    inits: tuple[str, ...] = ("kmeans++", "reference")
    seed: int = 0


@dataclass(frozen=True)
class TableSpec:
    """A parsed ``leaderboards/<name>.toml``."""

    name: str
    title: str
    kind: str
    split: str
    metrics: tuple[str, ...]
    rows: tuple[Row, ...]
    seeds: int = 1
    rank_by: str | None = None
    percents: tuple[float, ...] = (1, 2, 3, 4, 5)
    #: a warning written into the results file's header (e.g. the hardest-samples table's
    #: regression to the mean)
    caveat: str | None = None
    #: ensemble tables: the knob study (None: none)
    knobs: EnsembleKnobs | None = None
    path: Path | None = None
    #: the label of the row every other row is compared with (Δ vs reference, 95 % interval,
    #: verdict; None: no comparisons); never a hard-samples table's ranking row
    reference: str | None = None

    def row(self, label: str) -> Row:
        for row in self.rows:
            if row.label == label:
                return row
        raise KeyError(f"table {self.name!r} has no row {label!r}")


class SpecError(ValueError):
    """A table spec or the published registry is malformed (the message names the file)."""


def list_tables(folder: Path = LEADERBOARDS) -> list[str]:
    """Names of the table specs in `folder` (every ``*.toml`` except ``published.toml``)."""
    return sorted(p.stem for p in Path(folder).glob("*.toml") if p.stem != "published")


def load_table(name_or_path: str | Path, folder: Path = LEADERBOARDS) -> TableSpec:
    """Read and check a table spec by name (in `folder`) or path."""
    path = Path(name_or_path)
    if not path.suffix:
        path = Path(folder) / f"{name_or_path}.toml"
    if not path.is_file():
        known = ", ".join(list_tables(folder)) or "none"
        raise SpecError(f"{path}: no such table spec (known tables: {known})")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SpecError(f"{path}: not valid TOML: {exc}") from exc
    try:
        rows = tuple(
            Row(
                label=r["label"],
                predictor=r["predictor"],
                overrides=dict(r.get("set", {})),
                published=r.get("published"),
                ensemble=bool(r.get("ensemble", False)),
                member=r.get("member"),
            )
            for r in raw["rows"]
        )
        spec = TableSpec(
            name=raw.get("name", path.stem),
            title=raw.get("title", path.stem),
            kind=raw.get("kind", "rows"),
            split=raw.get("split", "val"),
            metrics=tuple(raw["metrics"]),
            rows=rows,
            seeds=int(raw.get("seeds", 1)),
            rank_by=raw.get("rank_by"),
            percents=tuple(raw.get("percents", (1, 2, 3, 4, 5))),
            caveat=raw.get("caveat"),
            knobs=_knobs(raw["knobs"], path) if "knobs" in raw else None,
            path=path,
            reference=raw.get("reference"),
        )
    except KeyError as exc:
        raise SpecError(f"{path}: missing required key {exc}") from exc
    _check_spec(spec, path)
    return spec


def _knobs(raw: Any, path: Path) -> EnsembleKnobs:
    """The ``[knobs]`` table of an ensemble spec."""
    if not isinstance(raw, dict):
        raise SpecError(f"{path}: [knobs] must be a table")
    unknown = set(raw) - {"member_counts", "inits", "seed"}
    if unknown:
        raise SpecError(f"{path}: [knobs] has unknown keys {sorted(unknown)}")
    default = EnsembleKnobs()
    try:
        knobs = EnsembleKnobs(
            member_counts=tuple(int(n) for n in raw.get("member_counts", default.member_counts)),
            inits=tuple(str(i) for i in raw.get("inits", default.inits)),
            seed=int(raw.get("seed", default.seed)))
    except (TypeError, ValueError) as exc:
        raise SpecError(f"{path}: [knobs]: {exc}") from exc
    if not knobs.member_counts or min(knobs.member_counts) < 1:
        raise SpecError(f"{path}: [knobs] member_counts must be positive integers")
    bad = [i for i in knobs.inits if i not in ("kmeans++", "reference")]
    if bad or not knobs.inits:
        raise SpecError(f"{path}: [knobs] inits must be 'kmeans++' and/or 'reference', not {bad}")
    return knobs


def _check_spec(spec: TableSpec, path: Path) -> None:
    from trajbench.experiments.kinds import KINDS

    if spec.kind not in KINDS:
        raise SpecError(f"{path}: kind {spec.kind!r} is not one of {tuple(KINDS)}")
    if not spec.rows:
        raise SpecError(f"{path}: no rows")
    labels = [r.label for r in spec.rows]
    if len(set(labels)) != len(labels):
        raise SpecError(f"{path}: duplicate row labels")
    if spec.seeds < 1:
        raise SpecError(f"{path}: seeds must be >= 1")
    for row in spec.rows:
        if row.member is not None and row.member not in MEMBER_CHOICES:
            raise SpecError(f"{path}: row {row.label!r}: member must be one of "
                            f"{MEMBER_CHOICES}, not {row.member!r}")
        if (row.member is not None or row.ensemble) and spec.kind != "ensemble":
            raise SpecError(f"{path}: row {row.label!r}: member / ensemble rows belong to "
                            f"kind = \"ensemble\" tables")
    if spec.reference is not None and spec.reference not in labels:
        raise SpecError(f"{path}: reference {spec.reference!r} must be one of the rows "
                        f"{labels}")
    if spec.knobs is not None and spec.kind != "ensemble":
        raise SpecError(f"{path}: [knobs] belongs to kind = \"ensemble\" tables")
    problem = KINDS[spec.kind].check(spec)
    if problem:
        raise SpecError(f"{path}: {problem}")


def load_published(path: Path | None = None) -> dict[str, dict[str, Any]]:
    """``{"ablation.dgfnet": {"source": ..., "dataset": ..., metric: value}}`` from the registry."""
    path = Path(path or LEADERBOARDS / "published.toml")
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise SpecError(f"{path}: cannot read the published registry: {exc}") from exc
    out: dict[str, dict[str, Any]] = {}
    for group, entries in raw.items():
        for key, entry in entries.items():
            if "source" not in entry:
                raise SpecError(f"{path}: [{group}.{key}] has no source")
            out[f"{group}.{key}"] = entry
    return out
