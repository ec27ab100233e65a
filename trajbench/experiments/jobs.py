"""Jobs: the training runs and evaluations a table needs, as typed engine requests.

`plan` turns a table spec, a `DataSource` and a `Scale` into `Job`s: one per learned row and
seed (a `TrainRequest` and the `EvalRequest` of its run) and one per parameter-free row (an
`EvalRequest` only). A job's id is the id of its result: for a trained job the run id
(`trajbench.engine.runs.run_hash` of the resolved `RunSpec`: predictor config, feature config,
data fingerprint, seed, recipe), for an evaluation-only job `trajbench.engine.api.evaluation_id`.
Neither depends on where the data lies, so moving the data root finds the same finished jobs.
The job folder is ``WORKDIR/runs/<predictor>-s<seed>-<id>``; its evaluation goes to
``eval-<split>/`` inside it.

Device and precision: a job's requests carry the **requested** precision (``auto`` included)
and device, so that the engine resolves them on the machine that runs the job (a submitit job
on a GPU node gets bf16 there even when the table was planned on a CPU host). The id, and so
the folder, must be known when the table is planned: it is computed with the precision the job
is expected to run in on its target device (`trajbench.precision.resolve_for_target`: `resolve`
where that device is present; ``auto`` for a CUDA target this host lacks is taken as bf16, an
assumption the plan states), kept as `Job.precision`. A job that then runs in another precision
keeps its planned folder; the run records what ran (``config.json``, ``metrics.json``, the
store's provenance), `Job.ran_precision` reads it back, and the table header states it. A tf32
or bf16 job's id differs from its fp32 twin's (fp32 ids are unchanged).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, is_dataclass, replace
from pathlib import Path
from typing import Any

from trajbench.engine.requests import EvalRequest, TrainRequest, check_device, check_workers
from trajbench.evaluation.results import EvalMetrics
from trajbench.experiments.specs import Row, Scale, TableSpec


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
    """One (predictor, resolved config, seed): an optional training run and its evaluation."""

    id: str
    predictor: str
    config: dict[str, Any]
    seed: int
    run_dir: Path
    evaluation: EvalRequest
    training: TrainRequest | None = None
    #: the concrete precision the id was computed with (what the job is expected to run in)
    precision: str = "fp32"

    @property
    def trains(self) -> bool:
        return self.training is not None

    def ran_precision(self) -> str | None:
        """The precision this job ran in, as its outputs record it: the training run's
        (``metrics.json`` ``precision``) and the evaluation's (provenance ``extra.precision``);
        ``"<train> training, <eval> evaluation"`` when they differ; None before the job is done
        or where nothing is recorded."""
        if not self.is_done():
            return None
        evaluated = _read_json(self.metrics_path).get("provenance", {}).get("extra", {})
        ran_eval = evaluated.get("precision")
        if self.training is None:
            return ran_eval
        ran_train = _read_json(self.run_dir / "metrics.json").get("precision") or \
            evaluated.get("train_precision")
        if ran_train is None or ran_eval is None or ran_train == ran_eval:
            return ran_train or ran_eval
        return f"{ran_train} training, {ran_eval} evaluation"

    @property
    def eval_dir(self) -> Path:
        return Path(self.evaluation.out)

    @property
    def store(self) -> Path:
        return self.eval_dir / "predictions.parquet"

    @property
    def metrics_path(self) -> Path:
        return self.eval_dir / "metrics.json"

    @property
    def error_log(self) -> Path:
        """Where a failed attempt's traceback is kept (`trajbench.experiments.launchers`)."""
        return self.run_dir / "error.log"

    def is_trained(self) -> bool:
        return self.training is None or (self.run_dir / "DONE").is_file()

    def is_evaluated(self) -> bool:
        return self.metrics_path.is_file() and self.store.is_file()

    def is_done(self) -> bool:
        return self.is_trained() and self.is_evaluated()

    def metrics(self) -> EvalMetrics | None:
        """The evaluation's metrics, None while it is not finished."""
        return EvalMetrics.read(self.metrics_path) if self.is_evaluated() else None

    def pending(self) -> list[TrainRequest | EvalRequest]:
        """The requests still to run, in order (training before its evaluation)."""
        steps: list[TrainRequest | EvalRequest] = []
        if self.training is not None and not self.is_trained():
            steps.append(self.training)
        if not self.is_evaluated():
            steps.append(self.evaluation)
        return steps

    def serves(self, row: Row) -> bool:
        """Whether this job's results belong to `row` (same predictor, same resolved config)."""
        return self.predictor == row.predictor and self.config == resolved_config(
            row.predictor, row.overrides)


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def resolved_config(predictor: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """The predictor's full config (defaults plus `overrides`) as a dict."""
    from trajbench.registry import PREDICTORS

    entry = PREDICTORS.get(predictor)
    if entry.config is None or not is_dataclass(entry.config):
        return dict(overrides)
    return asdict(entry.config(**entry.check(overrides)))


def _slug(text: str) -> str:
    keep = [c.lower() if c.isalnum() else "-" for c in text]
    return "-".join(filter(None, "".join(keep).split("-")))[:40]


def _has_parameters(predictor: str, overrides: dict[str, Any]) -> bool:
    from trajbench.registry import PREDICTORS

    model = PREDICTORS.get(predictor).build(**overrides)
    return any(p.requires_grad for p in model.parameters())


@dataclass(frozen=True)
class Runtime:
    """What every request of a table carries besides the recipe: the requested precision and
    device, the DataLoader workers (None: the device's default) and progress bars; `planned` is
    the concrete precision the ids are computed with."""

    precision: str = "fp32"
    device: str = "auto"
    workers: int | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        check_device(self.device)
        check_workers(self.workers)

    @property
    def planned(self) -> str:
        from trajbench.precision import resolve_for_target

        return resolve_for_target(self.precision, self.device)


def _training_job(row: Row, seed: int, source: DataSource, scale: Scale, split: str,
                  workdir: Path, runtime: Runtime, planned: str) -> Job:
    from trajbench.engine.api import resolve_train
    from trajbench.engine.runs import run_hash

    cache = workdir / "cache"
    lr_milestones, lr_values = scale.lr_schedule()
    request = TrainRequest(
        predictor=row.predictor, dataset=source.dataset, root=source.root, seed=seed,
        out=Path(), options=dict(source.options), overrides=dict(row.overrides),
        epochs=scale.epochs, batch_size=scale.batch_size, lr_milestones=lr_milestones,
        lr_values=lr_values, limit_train=source.limit_train, limit_val=source.limit_val,
        cache=cache, progress=runtime.progress, precision=runtime.precision,
        device=runtime.device, workers=runtime.workers)
    run_id = run_hash(resolve_train(request, world_size=1, precision=planned))
    run_dir = workdir / "runs" / f"{_slug(row.predictor)}-s{seed}-{run_id}"
    evaluation = EvalRequest(out=run_dir / f"eval-{split}", split=split, run=run_dir,
                             cache=cache, progress=runtime.progress,
                             precision=runtime.precision, device=runtime.device,
                             workers=runtime.workers)
    return Job(run_id, row.predictor, resolved_config(row.predictor, row.overrides), seed,
               run_dir, evaluation, replace(request, out=run_dir), planned)


def _evaluation_job(row: Row, source: DataSource, split: str, workdir: Path,
                    runtime: Runtime, planned: str) -> Job:
    from trajbench.engine.api import evaluation_id, horizon_overrides
    from trajbench.engine.data import data_fingerprint
    from trajbench.features.config import FeatureConfig
    from trajbench.registry import build_adapter

    adapter = build_adapter(source.dataset, source.options)
    layout = adapter.data_format(source.root, split)
    limit = source.limit_val if split == "val" else None
    config = resolved_config(row.predictor,
                             horizon_overrides(row.predictor, dict(row.overrides), layout))
    job_id = evaluation_id(row.predictor, config, FeatureConfig.for_dataset(layout).to_dict(),
                           data_fingerprint(adapter, source.root, split, limit), 0, split,
                           planned)
    run_dir = workdir / "runs" / f"{_slug(row.predictor)}-s0-{job_id}"
    evaluation = EvalRequest(
        out=run_dir / f"eval-{split}", split=split, predictor=row.predictor,
        dataset=source.dataset, root=source.root, options=dict(source.options),
        overrides=dict(row.overrides), limit=limit, cache=workdir / "cache",
        progress=runtime.progress, precision=runtime.precision, device=runtime.device,
        workers=runtime.workers)
    return Job(job_id, row.predictor, resolved_config(row.predictor, row.overrides), 0, run_dir,
               evaluation, precision=planned)


def plan(spec: TableSpec, source: DataSource, scale: Scale, workdir: Path,
         seeds: int | None = None, progress: bool = True, precision: str = "fp32",
         device: str = "auto", workers: int | None = None) -> list[Job]:
    """The jobs of `spec`: learned rows once per seed, parameter-free rows once (seed 0).

    Rows whose overrides resolve to the same config (an ensemble row and its single-model row)
    share jobs. Every request carries `precision` as asked (``auto`` too), `device` and
    `workers`; the ids are computed with the precision expected on `device`
    (`Runtime.planned`, module docstring)."""
    runtime = Runtime(precision, device, workers, progress)
    planned = runtime.planned  # also checks the precision's name
    n_seeds = seeds or spec.seeds
    workdir = Path(workdir)
    jobs: dict[str, Job] = {}
    for row in spec.rows:
        if _has_parameters(row.predictor, row.overrides):
            for seed in range(n_seeds):
                job = _training_job(row, seed, source, scale, spec.split, workdir, runtime,
                                    planned)
                jobs.setdefault(job.id, job)
        else:
            job = _evaluation_job(row, source, spec.split, workdir, runtime, planned)
            jobs.setdefault(job.id, job)
    return list(jobs.values())
