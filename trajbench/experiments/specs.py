"""Paper tables as experiments: a TOML spec → the runs it needs → a results table.

A **table spec** (``leaderboards/<name>.toml``) names its rows (registry names plus config
overrides), the split, the metrics and, per row, the key of the published numbers
(``leaderboards/published.toml``) it is compared against. `plan` turns a spec, a dataset and a
`Scale` into **jobs**: one training run per learned row and seed, and one evaluation per run
(predictors without parameters are evaluated without training). A job's folder name carries the
hash of everything that defines it, so finished work is found again and skipped: `reproduce` is
resumable at the granularity of a run (and a killed training run resumes from its last epoch).

Kinds of table: ``rows`` (one line per row, mean and standard deviation over seeds),
``ensemble`` (rows with ``ensemble = true`` are the K-means ensemble of that predictor's seeds),
``hard_samples`` (mean minFDE6 over the hardest k % of scenes ranked by the ``rank_by`` row) and
``efficiency`` (parameters and batch-1 latency beside accuracy).
"""

from __future__ import annotations

import hashlib
import json
import os
import tomllib
from dataclasses import asdict, dataclass, field, is_dataclass, replace
from pathlib import Path
from typing import Any

#: the folder with the table specs and ``published.toml`` (a source checkout's ``leaderboards/``)
LEADERBOARDS = Path(
    os.environ.get("TRAJBENCH_LEADERBOARDS", Path(__file__).resolve().parents[1] / "leaderboards")
)
KINDS = ("rows", "ensemble", "hard_samples", "efficiency")


@dataclass(frozen=True)
class Scale:
    """How big a reproduction is: epochs, batch, and how much data.

    ``synthetic_train`` / ``synthetic_val`` are the scene counts generated for the synthetic
    dataset; ``limit_train`` / ``limit_val`` cap real datasets (None: the whole split);
    ``synthetic_options`` are adapter options for the synthetic data (a smaller map radius gives
    fewer lane segments and faster smoke runs). ``lr_milestones`` / ``lr_values`` replace the
    polyline schedule's epochs and values (None: the reference ones).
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
    comparable_with_paper: bool = False

    def with_(self, **overrides: Any) -> Scale:
        return replace(self, **{k: v for k, v in overrides.items() if v is not None})


SCALES = {
    # smoke: minutes on 2 CPU cores; a short constant-then-decaying LR instead of the 50-epoch
    # polyline (whose warm-up alone is 5 epochs)
    "smoke": Scale(
        "smoke", epochs=6, synthetic_train=256, synthetic_val=64, limit_train=256, limit_val=64,
        synthetic_options={"map_radius": 20.0}, lr_milestones=(0, 3, 5),
        lr_values=(1e-3, 1e-3, 3e-4),
    ),
    "small": Scale(
        "small", epochs=12, synthetic_train=2048, synthetic_val=512, limit_train=20000,
        limit_val=4000,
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
    path: Path | None = None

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
            path=path,
        )
    except KeyError as exc:
        raise SpecError(f"{path}: missing required key {exc}") from exc
    _check_spec(spec, path)
    return spec


def _check_spec(spec: TableSpec, path: Path) -> None:
    if spec.kind not in KINDS:
        raise SpecError(f"{path}: kind {spec.kind!r} is not one of {KINDS}")
    if not spec.rows:
        raise SpecError(f"{path}: no rows")
    labels = [r.label for r in spec.rows]
    if len(set(labels)) != len(labels):
        raise SpecError(f"{path}: duplicate row labels")
    if spec.kind == "hard_samples" and spec.rank_by not in labels:
        raise SpecError(f"{path}: rank_by {spec.rank_by!r} must be one of the rows {labels}")
    if spec.seeds < 1:
        raise SpecError(f"{path}: seeds must be >= 1")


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


# ---------------------------------------------------------------------------------------- jobs


@dataclass(frozen=True)
class DataSource:
    """Where a table's data comes from: a dataset registry name, its root and adapter options."""

    dataset: str
    root: Path
    options: dict[str, Any] = field(default_factory=dict)
    limit_train: int | None = None
    limit_val: int | None = None


@dataclass(frozen=True)
class Job:
    """One (predictor, overrides, seed): an optional training run and its evaluation."""

    predictor: str
    overrides: dict[str, Any]
    seed: int
    run_dir: Path
    trains: bool
    cache_root: Path

    @property
    def eval_dir(self) -> Path:
        return self.run_dir / "eval"

    @property
    def store(self) -> Path:
        return self.eval_dir / "predictions.parquet"

    @property
    def metrics_path(self) -> Path:
        return self.eval_dir / "metrics.json"

    def serves(self, row: Row) -> bool:
        """Whether this job's results belong to `row` (same predictor, same resolved config)."""
        return self.predictor == row.predictor and resolved_config(
            self.predictor, self.overrides) == resolved_config(row.predictor, row.overrides)


def _digest(payload: dict[str, Any]) -> str:
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _slug(text: str) -> str:
    keep = [c.lower() if c.isalnum() else "-" for c in text]
    return "-".join(filter(None, "".join(keep).split("-")))[:40]


def job_identity(
    predictor: str, overrides: dict, seed: int, source: DataSource, scale: Scale, split: str
) -> dict[str, Any]:
    """Everything that defines a job's result (its hash names the job folder). The predictor's
    config is resolved first, so rows whose overrides give the same config share a job."""
    return {
        "predictor": predictor,
        "config": resolved_config(predictor, overrides),
        "seed": seed,
        "dataset": source.dataset,
        "root": str(Path(source.root).resolve()),
        "options": source.options,
        "limits": [source.limit_train, source.limit_val],
        "epochs": scale.epochs,
        "batch_size": scale.batch_size,
        "lr": [scale.lr_milestones, scale.lr_values],
        "split": split,
    }


def resolved_config(predictor: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """The predictor's full config (defaults plus `overrides`) as a dict."""
    from trajbench.registry import PREDICTORS

    entry = PREDICTORS.get(predictor)
    if entry.config is None or not is_dataclass(entry.config):
        return dict(overrides)
    return asdict(entry.config(**overrides))


def plan(
    spec: TableSpec, source: DataSource, scale: Scale, workdir: Path, seeds: int | None = None
) -> list[Job]:
    """The jobs of `spec`: learned rows once per seed, parameter-free rows once (seed 0).

    Rows with the same predictor and overrides (an ensemble row and its single-model row)
    share jobs."""
    from trajbench.registry import PREDICTORS

    n_seeds = seeds or spec.seeds
    jobs: dict[str, Job] = {}
    for row in spec.rows:
        trains = _has_parameters(PREDICTORS.get(row.predictor), row.overrides)
        for seed in range(n_seeds) if trains else [0]:
            ident = job_identity(row.predictor, row.overrides, seed, source, scale, spec.split)
            key = _digest(ident)
            run_dir = Path(workdir) / "runs" / f"{_slug(row.predictor)}-s{seed}-{key}"
            jobs.setdefault(key, Job(row.predictor, dict(row.overrides), seed, run_dir, trains,
                                     Path(workdir) / "cache"))
    return list(jobs.values())


def _has_parameters(entry, overrides: dict[str, Any]) -> bool:
    model = entry.build(**overrides)
    return any(p.requires_grad for p in model.parameters())


def is_trained(job: Job) -> bool:
    return not job.trains or (job.run_dir / "DONE").exists()


def is_evaluated(job: Job) -> bool:
    return job.metrics_path.is_file() and job.store.is_file()


# ----------------------------------------------------------------------------- commands


def train_argv(job: Job, source: DataSource, scale: Scale, progress: bool = True) -> list[str]:
    """``trajbench train`` arguments of a job (also what ``reproduce --plan`` prints)."""
    argv = ["train", "--predictor", job.predictor, "--dataset", source.dataset,
            "--root", str(source.root), "--seed", str(job.seed), "--out", str(job.run_dir),
            "--epochs", str(scale.epochs), "--batch-size", str(scale.batch_size),
            "--cache", str(job.cache_root)]
    argv += _option_args(source.options)
    argv += [a for k, v in job.overrides.items() for a in ("--set", f"{k}={json.dumps(v)}")]
    if source.limit_train is not None:
        argv += ["--limit-train", str(source.limit_train)]
    if source.limit_val is not None:
        argv += ["--limit-val", str(source.limit_val)]
    if scale.lr_milestones is not None:
        argv += ["--lr-milestones", ",".join(f"{v:g}" for v in scale.lr_milestones)]
    if scale.lr_values is not None:
        argv += ["--lr-values", ",".join(f"{v:g}" for v in scale.lr_values)]
    if not progress:
        argv.append("--no-progress")
    return argv


def eval_argv(job: Job, source: DataSource, split: str, progress: bool = True) -> list[str]:
    """``trajbench eval`` arguments of a job."""
    if job.trains:
        argv = ["eval", "--run", str(job.run_dir)]
    else:
        argv = ["eval", "--predictor", job.predictor, "--dataset", source.dataset,
                "--root", str(source.root)]
        argv += _option_args(source.options)
        argv += [a for k, v in job.overrides.items() for a in ("--set", f"{k}={json.dumps(v)}")]
        limit = source.limit_val if split == "val" else None
        if limit is not None:
            argv += ["--limit", str(limit)]
    argv += ["--split", split, "--out", str(job.eval_dir), "--cache", str(job.cache_root)]
    if not progress:
        argv.append("--no-progress")
    return argv


def _option_args(options: dict[str, Any]) -> list[str]:
    return [a for k, v in options.items() for a in ("--option", f"{k}={v}")]


def scale_record(scale: Scale) -> dict[str, Any]:
    """The scale as a JSON-able dict (for result headers)."""
    return asdict(scale)
