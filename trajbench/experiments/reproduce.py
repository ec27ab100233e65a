"""`reproduce`: run every pending job of a table, then write the table beside the paper's numbers.

The jobs (`trajbench.experiments.jobs.plan`) are typed engine requests; a launcher
(`trajbench.experiments.launchers`) runs them in this process (default), sends them to a
cluster through submitit, or the CLI prints them (``--plan``). A job that fails is reported
with its traceback and the others go on; its row is marked failed. Re-running skips finished
jobs (found by their id) and resumes an interrupted training run from its last epoch
checkpoint. The table is filled by the spec's kind (`trajbench.experiments.kinds`) from
whatever jobs are finished.
"""

from __future__ import annotations

import datetime as _dt
import json
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trajbench.engine.requests import EvalRequest, TrainRequest
from trajbench.engine.runs import read_config
from trajbench.experiments.jobs import DataSource, Job, plan
from trajbench.experiments.kinds import KINDS, AggregateContext
from trajbench.experiments.launchers import JobOutcome, Launcher, LocalLauncher
from trajbench.experiments.specs import (
    SCALES,
    Scale,
    TableSpec,
    load_published,
    load_table,
)
from trajbench.experiments.tables import RowResult, TableResult, write_table
from trajbench.experiments.verdicts import add_statistics
from trajbench.precision import machine_description
from trajbench.revision import git_revision

SYNTHETIC_SEED = 0


@dataclass(frozen=True)
class ReproduceSetup:
    """Everything `reproduce` needs besides the table."""

    dataset: str = "synthetic"
    root: Path | None = None
    options: dict[str, Any] = field(default_factory=dict)
    scale: Scale = SCALES["smoke"]
    seeds: int | None = None
    workdir: Path = Path("trajbench-work")
    #: where tables are written (None: ``workdir/results``; never into the installed package)
    results: Path | None = None
    progress: bool = True
    #: of every run and evaluation: ``fp32``, ``tf32``, ``bf16`` or ``auto``, carried by the
    #: jobs as asked (resolved where each runs); None: the scale's (`Scale.precision`)
    precision: str | None = None
    #: of every run and evaluation: ``auto``, ``cpu``, ``cuda`` or ``cuda:N``
    device: str = "auto"
    #: DataLoader workers of every run and evaluation (None: the device's default)
    workers: int | None = None
    #: bootstrap resamples and seed of the table's intervals (`trajbench.experiments.verdicts`)
    resamples: int = 10_000
    bootstrap_seed: int = 0

    def __post_init__(self) -> None:
        from trajbench.engine.requests import check_device, check_workers
        from trajbench.precision import PRECISIONS

        if self.precision is not None and self.precision not in PRECISIONS:
            raise ValueError(f"unknown precision {self.precision!r}; use one of "
                             f"{', '.join(PRECISIONS)}")
        check_device(self.device)
        check_workers(self.workers)

    @property
    def results_dir(self) -> Path:
        return Path(self.results) if self.results is not None else Path(self.workdir) / "results"

    @property
    def requested_precision(self) -> str:
        """``precision``, or the scale's when none was given (what the jobs' requests carry)."""
        return self.precision if self.precision is not None else self.scale.precision

    @property
    def planned_precision(self) -> str:
        """The concrete precision the jobs' ids are computed with: the requested one as it is
        expected to resolve on ``device`` (`trajbench.precision.resolve_for_target`; decided
        here, where the table is planned, while each job resolves it again where it runs)."""
        from trajbench.precision import resolve_for_target

        return resolve_for_target(self.requested_precision, self.device)

    @property
    def assumption(self) -> str | None:
        """What planning assumed about the target machine (None: nothing), for the plan."""
        from trajbench.precision import target_assumption

        return target_assumption(self.requested_precision, self.device)

    def stem(self, table: str) -> str:
        """The results file name (without suffix) of `table`: ``<table>-<dataset>-<scale>``,
        with ``-<precision>`` added when the planned precision is not what the scale's own
        precision is planned to (e.g. ``--precision bf16`` or ``tf32`` at the fp32 ``paper``
        scale). The header always states the precision that ran."""
        from trajbench.precision import resolve_for_target

        default = resolve_for_target(self.scale.precision, self.device)
        precision = self.planned_precision
        suffix = "" if precision == default else f"-{precision}"
        return f"{table}-{self.dataset}-{self.scale.name}{suffix}"


#: ``finish(ctx, result)``: adds sections to a result before it is written
Finisher = Callable[[AggregateContext, TableResult], None]


def synthetic_root(workdir: Path, scale: Scale, progress: bool = True) -> Path:
    """The default synthetic dataset of a scale (AV1 format with maps), generated if missing."""
    from trajbench.datasets.synthetic import generate

    root = Path(workdir) / "data" / (
        f"synthetic-av1-s{SYNTHETIC_SEED}-{scale.synthetic_train}x{scale.synthetic_val}"
    )
    for split, n in (("train", scale.synthetic_train), ("val", scale.synthetic_val)):
        done = root / f".{split}.done"
        if not done.exists():
            print(f"synthesising {n} {split} scenes into {root}")
            generate("av1", root, n, seed=SYNTHETIC_SEED, split=split, progress=progress)
            done.touch()
    return root


def data_source(setup: ReproduceSetup) -> DataSource:
    """The table's data: the synthetic default (generated on demand) or a given root."""
    options = dict(setup.options)
    if setup.dataset == "synthetic" and setup.root is None:
        root = synthetic_root(setup.workdir, setup.scale, setup.progress)
        options = {**setup.scale.synthetic_options, **options}
        return DataSource("synthetic", root, options)
    if setup.root is None:
        raise ValueError(f"--root is required for the {setup.dataset} dataset")
    limits = (None, None) if setup.dataset == "synthetic" else (
        setup.scale.limit_train, setup.scale.limit_val)
    return DataSource(setup.dataset, Path(setup.root), options, *limits)


def table_jobs(spec: TableSpec, setup: ReproduceSetup) -> tuple[DataSource, list[Job]]:
    """The table's data source and every one of its jobs (finished or not)."""
    source = data_source(setup)
    return source, plan(spec, source, setup.scale, setup.workdir, setup.seeds, setup.progress,
                        precision=setup.requested_precision, device=setup.device,
                        workers=setup.workers)


def pending_requests(spec: TableSpec, setup: ReproduceSetup) -> list[TrainRequest | EvalRequest]:
    """Every request still to run, in order (what ``reproduce --plan`` prints)."""
    _, jobs = table_jobs(spec, setup)
    return [request for job in jobs for request in job.pending()]


def reproduce(table: str | Path | TableSpec, setup: ReproduceSetup,
              aggregate_only: bool = False, finish: Finisher | None = None,
              launcher: Launcher | None = None) -> tuple[TableResult, Path, Path]:
    """Run every pending job of `table` (unless `aggregate_only`), then write its results.

    Returns ``(result, markdown path, json path)``."""
    spec = table if isinstance(table, TableSpec) else load_table(table)
    source, jobs = table_jobs(spec, setup)
    if setup.assumption:
        print(f"note: {setup.assumption}")
    outcomes: dict[Path, JobOutcome] = {}
    if not aggregate_only:
        outcomes = (launcher or LocalLauncher()).launch(jobs)
    ctx = AggregateContext(spec, jobs, source, Path(setup.workdir), setup.progress)
    result = aggregate(ctx, setup, outcomes)
    stem = setup.stem(spec.name)
    results_dir = Path(setup.results_dir)
    figures: list[Path | None] = [*KINDS[spec.kind].finish(ctx, result, results_dir / stem)]
    if finish is not None:
        finish(ctx, result)
    md, js = write_table(result, Path(setup.results_dir), stem)
    print(f"wrote {md} and {js}")
    if spec.kind == "efficiency":
        figures.append(efficiency_plot(result, Path(setup.results_dir) / f"{stem}.png"))
    for metric in CURVE_METRICS:
        figures.append(curves_plot(ctx, result, metric,
                                   Path(setup.results_dir) / f"{stem}-{metric}.png"))
    for png in figures:
        if png is not None:
            print(f"wrote {png}")
    return result, md, js


#: metrics whose validation curves (every trained row, one line each) go beside a results file
CURVE_METRICS = ("min_fde_k6", "brier_min_fde_k6")


def curves_plot(ctx: AggregateContext, result: TableResult, metric: str,
                out: Path) -> Path | None:
    """Validation `metric` per epoch of every row's first finished training run against the
    optimiser step, with the constant-velocity row's value as the floor line; None when no row
    trains or the runs do not log `metric`."""
    from trajbench.plots import plot_val_comparison

    runs = KINDS[ctx.spec.kind].curve_runs(ctx)
    if not runs:
        return None
    floor_row = next((r for r in result.rows if r.predictor == "constant_velocity"), None)
    floor = floor_row.mean(metric) if floor_row is not None else None
    header = result.header
    which = "every seed" if ctx.spec.kind == "ensemble" else "first seed of each row"
    title = (f"val {metric}: {ctx.spec.name}, {header['dataset']}, {header['scale']}, "
             f"{header['precision'].split(' ')[0].rstrip(':;')}, {which}")
    try:
        return plot_val_comparison(runs, out, metric=metric, floor=floor, title=title)
    except ValueError:  # a run without this metric in its log: no figure rather than a crash
        return None


def efficiency_plot(result: TableResult, out: Path) -> Path | None:
    """The params-vs-accuracy figure of an efficiency table (learned rows with a score)."""
    from trajbench.plots import params_vs_accuracy

    rows = [r for r in result.rows if r.mean("parameters") and r.mean("brier_min_fde_k6")]
    if not rows:
        return None
    paper = {r.label: (r.published["parameters"], r.published["brier_min_fde_k6"])
             for r in result.rows
             if "parameters" in r.published and "brier_min_fde_k6" in r.published}
    return params_vs_accuracy(
        [r.label for r in rows], [float(r.mean("parameters") or 0) for r in rows],
        [float(r.mean("brier_min_fde_k6") or 0) for r in rows], out, published=paper,
        title=f"{result.title} ({result.header['dataset']}, {result.header['scale']})",
    )


# ----------------------------------------------------------------------------- aggregation


def aggregate(ctx: AggregateContext, setup: ReproduceSetup,
              outcomes: dict[Path, JobOutcome] | None = None) -> TableResult:
    """The table from whatever jobs are finished (missing ones leave their row pending), with
    every row's interval and its difference from the spec's reference row
    (`trajbench.experiments.verdicts.add_statistics`)."""
    outcomes = outcomes or {}
    spec, kind = ctx.spec, KINDS[ctx.spec.kind]
    published = load_published()
    rows = []
    for row in spec.rows:
        mine = [j for j in ctx.jobs if j.serves(row)]
        result = RowResult(row.label, row.predictor, trained=any(j.trains for j in mine))
        if row.published:
            entry = published.get(row.published)
            if entry is None:
                raise ValueError(f"{spec.path}: row {row.label!r} refers to unknown published "
                                 f"entry {row.published!r}")
            result.published = {m: float(entry[m]) for m in spec.metrics if m in entry}
            result.published_source = f"{entry['source']} ({entry['dataset']} {entry['split']})"
        failed = [(j, outcomes[j.run_dir]) for j in mine
                  if j.run_dir in outcomes and outcomes[j.run_dir].failed]
        submitted = [(j, outcomes[j.run_dir]) for j in mine
                     if j.run_dir in outcomes and outcomes[j.run_dir].state == "submitted"]
        done = [j for j in mine if j.is_evaluated()]
        shown = kind.select(ctx, row, done)
        if failed:
            job, outcome = failed[0]
            result.status = outcome.status(job)
            result.error = outcome.error
        elif submitted:
            result.status = submitted[0][1].status(submitted[0][0])
        elif len(done) < len(mine):
            result.status = f"pending ({len(done)}/{len(mine)} runs)"
        if shown:
            kind.fill(ctx, row, result, shown)
            result.learning = _learning(shown)
        rows.append(result)
    table = TableResult(spec.name, spec.title, list(spec.metrics), rows, _header(ctx, setup))
    add_statistics(table, spec.reference, setup.resamples, setup.bootstrap_seed)
    return table


def _learning(done: list[Job], metric: str = "min_fde_k6") -> tuple[float, float] | None:
    """Mean over the trained jobs of the first and last validated epoch's `metric`."""
    pairs = []
    for job in done:
        path = job.run_dir / "metrics.json"
        if not job.trains or not path.is_file():
            continue
        vals = [h["val"][metric] for h in json.loads(path.read_text()).get("history", [])
                if h.get("val") and metric in h["val"]]
        if vals:
            pairs.append((vals[0], vals[-1]))
    if not pairs:
        return None
    return (float(np.mean([p[0] for p in pairs])), float(np.mean([p[1] for p in pairs])))


def _precision_note(precision: str) -> str:
    """The header's words for one concrete precision."""
    if precision == "fp32":
        return "fp32"
    if precision == "tf32":
        return ("tf32 (TF32 matmuls and convolutions on CUDA, fp32 weights; not bit-comparable "
                "with fp32; on a CPU the fp32 arithmetic)")
    return f"{precision} (autocast, fp32 weights and optimiser state; not bit-comparable with fp32)"


def _counted(keys: list[str], unit: str) -> str:
    """``"a (2 runs), b (1 run)"``: each distinct key of `keys`, sorted, with its count."""
    counts = Counter(keys)
    return ", ".join(f"{key} ({n} {unit}{'s' * (n != 1)})" for key, n in sorted(counts.items()))


def precision_header(planned: str, jobs: list[Job]) -> str:
    """The header's precision line: what the finished jobs ran in (`Job.ran_precision`), the
    planned precision while none has finished. One precision: its note; several: ``mixed:``
    with each and its job count. A precision that differs from the planned one says so."""
    ran_in = [ran for ran in (job.ran_precision() for job in jobs) if ran is not None]
    if not ran_in:
        return _precision_note(planned)
    if len(set(ran_in)) == 1:
        ran = ran_in[0]
        text = _precision_note(ran) if ran in ("fp32", "tf32", "bf16") else ran
        return text if ran == planned else f"{text}; planned {planned}"
    return f"mixed: {_counted(ran_in, 'job')}; planned {planned}"


def _trained(jobs: list[Job]) -> list[Job]:
    """The finished training jobs of `jobs` (a pending or interrupted run is in the status
    column, not in the header)."""
    return [job for job in jobs if job.trains and job.is_trained()]


def training_revisions(jobs: list[Job]) -> str | None:
    """The code revisions the table's finished training runs were trained at (``config.json``
    runtime ``git_revision``), with run counts; None when no finished job trains."""
    revisions = [((read_config(job.run_dir) or {}).get("runtime") or {}).get("git_revision")
                 or "not recorded" for job in _trained(jobs)]
    return _counted(revisions, "run") if revisions else None


def training_hardware(jobs: list[Job]) -> str | None:
    """The machines the table's finished training runs were trained on (``metrics.json``
    ``hardware``, several joined by `` + `` for a run that a resume moved), with run counts;
    ``not recorded`` for runs trained before trajbench recorded it; None when no finished job
    trains."""
    machines = [" + ".join(_recorded_hardware(job.run_dir / "metrics.json"))
                for job in _trained(jobs)]
    return _counted(machines, "run") if machines else None


def _recorded_hardware(metrics_path: Path) -> list[str]:
    """A training run's ``hardware`` list from its ``metrics.json``; ``["not recorded"]``
    without one."""
    if not metrics_path.is_file():
        return ["not recorded"]
    return json.loads(metrics_path.read_text()).get("hardware") or ["not recorded"]


def _header(ctx: AggregateContext, setup: ReproduceSetup) -> dict[str, Any]:
    scale, source = setup.scale, ctx.source
    seeds = setup.seeds or ctx.spec.seeds
    data_note = (f"{scale.synthetic_train} train / {scale.synthetic_val} val synthetic scenes"
                 if source.dataset == "synthetic" else
                 f"limits train {source.limit_train or 'all'} / val {source.limit_val or 'all'}")
    return {
        "dataset": source.dataset,
        "root": str(source.root),
        "split": ctx.spec.split,
        "scale": scale.name,
        "data_note": data_note,
        "epochs": scale.epochs,
        "lr_schedule": scale.describe_lr(),
        "batch_size": scale.batch_size,
        "seeds": seeds,
        "precision": precision_header(setup.planned_precision, ctx.jobs),
        "device": setup.device,
        "runs": len(ctx.jobs),
        "hardware": machine_description(),  # where the table was aggregated
        "git_revision": git_revision(),
        "training_revisions": training_revisions(ctx.jobs),
        "training_hardware": training_hardware(ctx.jobs),
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "scale_note": scale.note or None,
        "caveat": ctx.spec.caveat,
        "comparable_with_paper": scale.comparable_with_paper and source.dataset == "av1",
    }
