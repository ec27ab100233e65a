"""Table kinds: how a table's finished jobs fill its rows, one class per kind.

* `RowsKind` (``rows``): one line per row, mean and standard deviation over seeds;
* `EnsembleKind` (``ensemble``): rows with ``ensemble = true`` are the K-means ensemble of that
  predictor's seeds (scored once, cached under ``WORKDIR/ensembles``);
* `HardSamplesKind` (``hard_samples``): minFDE6 over the hardest k % of scenes, ranked by the
  ``rank_by`` row's per-scene minFDE6;
* `EfficiencyKind` (``efficiency``): parameters and batch-1 latency beside accuracy.

A kind gets an `AggregateContext` (the spec, every job, the data, the workdir) and fills one
`RowResult` from the row's finished jobs.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from trajbench.evaluation.results import EvalMetrics
from trajbench.experiments.jobs import DataSource, Job
from trajbench.experiments.specs import Row, TableSpec
from trajbench.experiments.tables import RowResult


@dataclass(frozen=True)
class AggregateContext:
    """What a kind may read while it fills rows."""

    spec: TableSpec
    jobs: list[Job]
    source: DataSource
    workdir: Path
    progress: bool = False

    def finished(self, row: Row) -> list[Job]:
        return [j for j in self.jobs if j.serves(row) and j.is_evaluated()]


class TableKind:
    """The default behaviour: mean over seeds of each spec metric (``rows``)."""

    name = "rows"
    summary = "trains every row"

    def check(self, spec: TableSpec) -> str | None:
        """A problem with `spec` for this kind (None: fine)."""
        return None

    def describe(self, spec: TableSpec) -> str:
        """One phrase for ``reproduce --list``."""
        return self.summary

    def fill(self, ctx: AggregateContext, row: Row, result: RowResult, done: list[Job]) -> None:
        for metrics in _all_metrics(done):
            for m in ctx.spec.metrics:
                if m in metrics.metrics:
                    result.values.setdefault(m, []).append(float(metrics.metrics[m]))


class RowsKind(TableKind):
    pass


class EnsembleKind(TableKind):
    name = "ensemble"
    summary = "trains the seeds, ensembles them"

    def fill(self, ctx: AggregateContext, row: Row, result: RowResult, done: list[Job]) -> None:
        if not row.ensemble:
            super().fill(ctx, row, result, done)
            return
        if len(done) < 2:
            result.status = "pending (an ensemble needs 2+ finished seeds)"
            return
        scored = ensemble_metrics(done, ctx.source, ctx.workdir, ctx.progress)
        for m in ctx.spec.metrics:
            if m in scored["metrics"]:
                result.values[m] = [float(scored["metrics"][m])]


class HardSamplesKind(TableKind):
    name = "hard_samples"

    def check(self, spec: TableSpec) -> str | None:
        labels = [r.label for r in spec.rows]
        if spec.rank_by not in labels:
            return f"rank_by {spec.rank_by!r} must be one of the rows {labels}"
        return None

    def describe(self, spec: TableSpec) -> str:
        return f"ranks scenes by {spec.rank_by}"

    def fill(self, ctx: AggregateContext, row: Row, result: RowResult, done: list[Job]) -> None:
        from trajbench.metrics.hardest import hardest_subsets

        assert ctx.spec.rank_by is not None  # check() guarantees it
        selectors = _all_metrics(ctx.finished(ctx.spec.row(ctx.spec.rank_by)))
        if not selectors:
            result.status = f"pending (needs the {ctx.spec.rank_by} runs to rank scenes)"
            return
        ids = np.sort(selectors[0].per_scenario("min_fde_k6")[0])
        ranking = np.mean([m.aligned(ids) for m in selectors], axis=0)
        subsets = hardest_subsets(ranking, ids.tolist(), ctx.spec.percents)
        for metrics in _all_metrics(done):
            values = metrics.aligned(ids)
            result.values.setdefault("min_fde_k6", []).append(float(values.mean()))
            for p, idx in subsets.items():
                key = f"min_fde_k6_top{p:g}pct"
                result.values.setdefault(key, []).append(float(values[idx.numpy()].mean()))


class EfficiencyKind(TableKind):
    name = "efficiency"
    summary = "times a batch-1 forward"

    def fill(self, ctx: AggregateContext, row: Row, result: RowResult, done: list[Job]) -> None:
        from trajbench.evaluation.efficiency import parameter_count
        from trajbench.registry import PREDICTORS

        super().fill(ctx, row, result, done)
        model = PREDICTORS.get(row.predictor).build(**row.overrides)
        result.values["parameters"] = [float(parameter_count(model))]
        latency = latency_ms(model, ctx.source, ctx.workdir)
        if latency is not None:
            result.values["latency_b1_ms"] = [latency]


KINDS: dict[str, TableKind] = {k.name: k for k in (RowsKind(), EnsembleKind(),
                                                    HardSamplesKind(), EfficiencyKind())}


def _all_metrics(done: list[Job]) -> list[EvalMetrics]:
    return [m for m in (j.metrics() for j in done) if m is not None]


def ensemble_metrics(done: list[Job], source: DataSource, workdir: Path,
                     progress: bool = False) -> dict:
    """Score of the K-means ensemble of the jobs' stores (cached by the member job ids)."""
    from trajbench.evaluation.ensemble_stores import ensemble_stores
    from trajbench.evaluation.ground_truth import load_ground_truth
    from trajbench.evaluation.results import dumps_strict, restore_non_finite
    from trajbench.evaluation.scoring import score_store
    from trajbench.evaluation.store import PredictionStore
    from trajbench.io import atomic_write_text, stable_digest
    from trajbench.registry import build_adapter

    key = stable_digest({"members": sorted(j.id for j in done)}, 12)
    out = Path(workdir) / "ensembles" / key
    metrics_path = out / "metrics.json"
    if metrics_path.is_file():
        return restore_non_finite(json.loads(metrics_path.read_text()))
    stores = [PredictionStore.read(j.store) for j in done]
    ensemble = ensemble_stores(stores)
    ensemble.write(out / "predictions.parquet")
    adapter = build_adapter(source.dataset, source.options)
    split = stores[0].provenance.split
    truth, _ = load_ground_truth(adapter, source.root, split,
                                 scenario_ids=list(ensemble.scenarios()), progress=progress)
    protocol = "av1" if adapter.data_format(source.root, split) == "av1" else "av2"
    scored = score_store(ensemble, truth, protocol=protocol)
    atomic_write_text(metrics_path, dumps_strict(scored, indent=1))
    return scored


def latency_ms(model, source: DataSource, workdir: Path) -> float | None:
    """Median batch-1 forward latency (ms) over up to 8 val scenes of the table's data."""
    from trajbench.data.batch import SceneDataset, collate_scenes
    from trajbench.engine.data import prepare_split
    from trajbench.evaluation.efficiency import forward_latency
    from trajbench.registry import build_adapter

    adapter = build_adapter(source.dataset, source.options)
    prepared = prepare_split(adapter, source.dataset, source.root, "val",
                             Path(workdir) / "cache", limit=source.limit_val, progress=False)
    ds = SceneDataset(prepared.cache_dir)
    batches = [collate_scenes([ds[i]]) for i in range(min(8, len(ds)))]
    if not batches:
        return None
    return 1000 * forward_latency(model, batches, repeats=5).median_s
