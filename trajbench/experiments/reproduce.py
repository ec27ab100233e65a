"""`trajbench reproduce`: train and evaluate every pending job of a table, then write the table.

Jobs run one after another in this process through the same code paths as ``trajbench train``
and ``trajbench eval`` (their argument lists are what ``--plan`` prints, so a cluster can run
them instead). A job that fails is reported and the others go on; its row is marked failed.
Re-running the command skips finished jobs (found by the hash in their folder name) and resumes
an interrupted training run from its last epoch checkpoint.
"""

from __future__ import annotations

import datetime as _dt
import json
import shlex
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from trajbench.experiments.specs import (
    LEADERBOARDS,
    SCALES,
    DataSource,
    Job,
    Scale,
    TableSpec,
    eval_argv,
    is_evaluated,
    is_trained,
    load_published,
    load_table,
    plan,
    train_argv,
)
from trajbench.experiments.tables import RowResult, TableResult, git_revision, hardware, write_table

SYNTHETIC_SEED = 0


@dataclass(frozen=True)
class ReproduceSetup:
    """Everything `reproduce` needs besides the table."""

    dataset: str = "synthetic"
    root: Path | None = None
    options: dict[str, Any] | None = None
    scale: Scale = SCALES["smoke"]
    seeds: int | None = None
    workdir: Path = Path("trajbench-work")
    results_dir: Path = LEADERBOARDS / "results"
    progress: bool = True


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
    options = dict(setup.options or {})
    if setup.dataset == "synthetic" and setup.root is None:
        root = synthetic_root(setup.workdir, setup.scale, setup.progress)
        options = {**setup.scale.synthetic_options, **options}
        return DataSource("synthetic", root, options)
    if setup.root is None:
        raise ValueError(f"--root is required for the {setup.dataset} dataset")
    limits = (None, None) if setup.dataset == "synthetic" else (
        setup.scale.limit_train, setup.scale.limit_val)
    return DataSource(setup.dataset, Path(setup.root), options, *limits)


def run_job(job: Job, source: DataSource, scale: Scale, split: str, progress: bool) -> str:
    """Train (if needed) and evaluate one job; returns "done" or "failed: <reason>"."""
    from trajbench.cli import main

    steps = []
    if not is_trained(job):
        steps.append(train_argv(job, source, scale, progress))
    if not is_evaluated(job):
        steps.append(eval_argv(job, source, split, progress))
    for argv in steps:
        print("$ trajbench " + shlex.join(argv), flush=True)
        try:
            code = main(argv)
        except Exception as exc:  # one failed job never stops the table
            traceback.print_exc()
            return f"failed: {type(exc).__name__}: {exc}"
        if code:
            return f"failed: trajbench {argv[0]} exited with {code}"
    return "done"


def plan_commands(spec: TableSpec, setup: ReproduceSetup) -> list[str]:
    """One shell command per pending step (train, then eval) of the table's jobs."""
    source = data_source(setup)
    lines = []
    for job in plan(spec, source, setup.scale, setup.workdir, setup.seeds):
        if not is_trained(job):
            lines.append("trajbench " + shlex.join(train_argv(job, source, setup.scale, False)))
        if not is_evaluated(job):
            lines.append("trajbench " + shlex.join(eval_argv(job, source, spec.split, False)))
    return lines


def reproduce(table: str | Path | TableSpec, setup: ReproduceSetup, aggregate_only: bool = False,
              finish=None):
    """Run every pending job of `table` (unless `aggregate_only`), then write its results.

    `finish(spec, jobs, source, result)` may add sections to the result before it is written."""
    spec = table if isinstance(table, TableSpec) else load_table(table)
    source = data_source(setup)
    jobs = plan(spec, source, setup.scale, setup.workdir, setup.seeds)
    status: dict[Path, str] = {}
    if not aggregate_only:
        for i, job in enumerate(jobs, 1):
            print(f"[{i}/{len(jobs)}] {job.predictor} seed {job.seed} -> {job.run_dir}",
                  flush=True)
            status[job.run_dir] = run_job(job, source, setup.scale, spec.split, setup.progress)
    result = aggregate(spec, jobs, source, setup, status)
    if finish is not None:
        finish(spec, jobs, source, result)
    stem = f"{spec.name}-{setup.dataset}-{setup.scale.name}"
    md, js = write_table(result, Path(setup.results_dir), stem)
    print(f"wrote {md} and {js}")
    if spec.kind == "efficiency":
        png = efficiency_plot(result, Path(setup.results_dir) / f"{stem}.png")
        if png is not None:
            print(f"wrote {png}")
    return result, md, js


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
        [r.label for r in rows], [r.mean("parameters") for r in rows],
        [r.mean("brier_min_fde_k6") for r in rows], out, published=paper,
        title=f"{result.title} ({result.header['dataset']}, {result.header['scale']})",
    )


# ----------------------------------------------------------------------------- aggregation


def _job_metrics(job: Job) -> dict[str, Any] | None:
    if not is_evaluated(job):
        return None
    return json.loads(job.metrics_path.read_text())


def aggregate(spec: TableSpec, jobs: list[Job], source: DataSource, setup: ReproduceSetup,
              status: dict[Path, str] | None = None) -> TableResult:
    """The table from whatever jobs are finished (missing ones leave their row pending)."""
    status = status or {}
    published = load_published()
    rows = []
    for row in spec.rows:
        mine = [j for j in jobs if j.serves(row)]
        result = RowResult(row.label, row.predictor)
        if row.published:
            entry = published.get(row.published)
            if entry is None:
                raise ValueError(f"{spec.path}: row {row.label!r} refers to unknown published "
                                 f"entry {row.published!r}")
            result.published = {m: float(entry[m]) for m in spec.metrics if m in entry}
            result.published_source = f"{entry['source']} ({entry['dataset']} {entry['split']})"
        failed = [status[j.run_dir] for j in mine if status.get(j.run_dir, "").startswith("fail")]
        done = [j for j in mine if is_evaluated(j)]
        if failed:
            result.status = failed[0]
        elif len(done) < len(mine):
            result.status = f"pending ({len(done)}/{len(mine)} runs)"
        if done:
            _fill_row(spec, row, result, done, jobs, source, setup)
            result.learning = _learning(done)
        rows.append(result)
    return TableResult(spec.name, spec.title, list(spec.metrics), rows, _header(spec, source,
                                                                             setup, jobs))


def _fill_row(spec, row, result, done, jobs, source, setup) -> None:
    metrics = [_job_metrics(j) for j in done]
    if spec.kind == "ensemble" and row.ensemble:
        if len(done) < 2:
            result.status = "pending (an ensemble needs 2+ finished seeds)"
            return
        ens = _ensemble_metrics(done, source, setup)
        for m in spec.metrics:
            if m in ens["metrics"]:
                result.values[m] = [float(ens["metrics"][m])]
        return
    if spec.kind == "hard_samples":
        _fill_hard(spec, row, result, done, jobs)
        return
    for m in spec.metrics:
        vals = [float(x["metrics"][m]) for x in metrics if m in x["metrics"]]
        if vals:
            result.values[m] = vals
    if spec.kind == "efficiency":
        from trajbench.evaluation.efficiency import parameter_count
        from trajbench.registry import PREDICTORS

        model = PREDICTORS.get(row.predictor).build(**row.overrides)
        result.values["parameters"] = [float(parameter_count(model))]
        latency = _latency_ms(model, source, setup)
        if latency is not None:
            result.values["latency_b1_ms"] = [latency]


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


def _per_scenario(job: Job, key: str = "min_fde_k6") -> tuple[np.ndarray, np.ndarray]:
    metrics = _job_metrics(job)
    per = metrics[metrics["protocol"]]["per_scenario"]
    return np.asarray(per["scenario_ids"]), np.asarray(per[key], dtype=np.float64)


def _fill_hard(spec: TableSpec, row, result: RowResult, done: list[Job], jobs: list[Job]) -> None:
    from trajbench.metrics.hardest import hardest_subsets

    selector_row = spec.row(spec.rank_by)
    selector_jobs = [j for j in jobs if j.serves(selector_row) and is_evaluated(j)]
    if not selector_jobs:
        result.status = f"pending (needs the {spec.rank_by} runs to rank scenes)"
        return
    ids, _ = _per_scenario(selector_jobs[0])
    order = np.argsort(ids)
    ids = ids[order]
    ranking = np.mean([_aligned(j, ids) for j in selector_jobs], axis=0)
    subsets = hardest_subsets(ranking, ids, spec.percents)
    for job in done:
        values = _aligned(job, ids)
        result.values.setdefault("min_fde_k6", []).append(float(values.mean()))
        for p, idx in subsets.items():
            key = f"min_fde_k6_top{p:g}pct"
            result.values.setdefault(key, []).append(float(values[idx.numpy()].mean()))


def _aligned(job: Job, ids: np.ndarray, key: str = "min_fde_k6") -> np.ndarray:
    """The job's per-scenario `key` in the order of `ids` (every id must be present)."""
    own_ids, values = _per_scenario(job, key)
    lookup = dict(zip(own_ids.tolist(), values.tolist(), strict=True))
    missing = [i for i in ids.tolist() if i not in lookup]
    if missing:
        raise ValueError(f"{job.metrics_path}: no per-scenario minFDE for {len(missing)} "
                         f"scenarios (e.g. {missing[0]})")
    return np.array([lookup[i] for i in ids.tolist()])


def _ensemble_metrics(done: list[Job], source: DataSource, setup: ReproduceSetup) -> dict:
    """Score of the K-means ensemble of the jobs' stores (cached by the member folders)."""
    from trajbench.evaluation.ensemble_stores import ensemble_stores
    from trajbench.evaluation.ground_truth import load_ground_truth
    from trajbench.evaluation.scoring import score_store
    from trajbench.evaluation.store import PredictionStore
    from trajbench.experiments.specs import _digest
    from trajbench.io import atomic_write_text
    from trajbench.registry import DATASETS

    key = _digest({"members": sorted(str(j.run_dir.resolve()) for j in done)})
    out = Path(setup.workdir) / "ensembles" / key
    metrics_path = out / "metrics.json"
    if metrics_path.is_file():
        return json.loads(metrics_path.read_text())
    stores = [PredictionStore.read(j.store) for j in done]
    ensemble = ensemble_stores(stores)
    ensemble.write(out / "predictions.parquet")
    adapter = DATASETS.get(source.dataset).build(**source.options)
    split = stores[0].provenance.split
    truth, _ = load_ground_truth(adapter, source.root, split,
                                 scenario_ids=list(ensemble.scenarios()), progress=setup.progress)
    protocol = "av1" if adapter.data_format(source.root, split) == "av1" else "av2"
    scored = score_store(ensemble, truth, protocol=protocol)
    atomic_write_text(metrics_path, json.dumps(scored, indent=1, default=float))
    return scored


def _latency_ms(model, source: DataSource, setup: ReproduceSetup) -> float | None:
    """Median batch-1 forward latency (ms) over up to 8 val scenes of the table's data."""
    from trajbench.data.batch import SceneDataset, collate_scenes
    from trajbench.engine.evaluate import prepare_split
    from trajbench.evaluation.efficiency import forward_latency

    _, cache_dir, _ = prepare_split(source.dataset, source.root, "val",
                                    Path(setup.workdir) / "cache", source.options,
                                    source.limit_val, progress=False)
    ds = SceneDataset(cache_dir)
    batches = [collate_scenes([ds[i]]) for i in range(min(8, len(ds)))]
    if not batches:
        return None
    return 1000 * forward_latency(model, batches, repeats=5).median_s


def _header(spec: TableSpec, source: DataSource, setup: ReproduceSetup, jobs) -> dict[str, Any]:
    scale = setup.scale
    seeds = setup.seeds or spec.seeds
    data_note = (f"{scale.synthetic_train} train / {scale.synthetic_val} val synthetic scenes"
                 if source.dataset == "synthetic" else
                 f"limits train {source.limit_train or 'all'} / val {source.limit_val or 'all'}")
    return {
        "dataset": source.dataset,
        "root": str(source.root),
        "split": spec.split,
        "scale": scale.name,
        "data_note": data_note,
        "epochs": scale.epochs,
        "batch_size": scale.batch_size,
        "seeds": seeds,
        "runs": len(jobs),
        "hardware": hardware(),
        "git_revision": git_revision(Path(__file__).parent),
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "comparable_with_paper": scale.comparable_with_paper and source.dataset == "av1",
    }
