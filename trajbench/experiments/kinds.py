"""Table kinds: how a table's finished jobs fill its rows, one class per kind.

* `RowsKind` (``rows``): one line per row, mean and standard deviation over seeds;
* `EnsembleKind` (``ensemble``): rows with ``ensemble = true`` are the K-means ensemble of that
  predictor's seeds (scored once, cached under ``WORKDIR/ensembles``);
* `HardSamplesKind` (``hard_samples``): minFDE6 over the hardest k % of scenes, ranked by the
  ``rank_by`` row's per-scene minFDE6;
* `EfficiencyKind` (``efficiency``): parameters and batch-1 latency beside accuracy.

A kind gets an `AggregateContext` (the spec, every job, the data, the workdir), picks the
finished jobs a row shows (`select`), fills one `RowResult` from them (`fill`), and may add
sections and figures to the whole result (`finish`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from trajbench.evaluation.results import EvalMetrics
from trajbench.evaluation.statistics import ScenarioValues
from trajbench.experiments.jobs import DataSource, Job
from trajbench.experiments.specs import Row, TableSpec
from trajbench.experiments.tables import RowResult, TableResult


@dataclass(frozen=True)
class AggregateContext:
    """What a kind may read while it fills rows."""

    spec: TableSpec
    jobs: list[Job]
    source: DataSource
    workdir: Path
    progress: bool = False
    #: what a kind computes once per aggregation and reuses across rows (e.g. a scorer)
    cache: dict[str, Any] = field(default_factory=dict)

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

    def select(self, ctx: AggregateContext, row: Row, done: list[Job]) -> list[Job]:
        """The finished jobs that `row` shows (default: all of them)."""
        return done

    def fill(self, ctx: AggregateContext, row: Row, result: RowResult, done: list[Job]) -> None:
        """Each job's value of every spec metric and its per-scenario values (what the
        intervals resample), keyed by the job's seed."""
        for job, metrics in _job_metrics(done):
            scores = metrics.protocol_scores()
            for m in ctx.spec.metrics:
                if m in metrics.metrics:
                    result.add_sample(m, job.seed, float(metrics.metrics[m]),
                                      _sample(scores, m, str(job.metrics_path)))

    def finish(self, ctx: AggregateContext, result: TableResult, stem: Path) -> list[Path]:
        """Add sections (and data in ``result.extra``) after the rows; figures go to
        ``<stem>-<name>.png``. Returns the figures written (default: none)."""
        return []

    def curve_runs(self, ctx: AggregateContext) -> list[tuple[str, Path]]:
        """``(label, run folder)`` of the training runs whose validation curves go beside the
        table: the first finished seed of every trained row."""
        runs = []
        for row in ctx.spec.rows:
            done = [j for j in ctx.finished(row)
                    if j.trains and (j.run_dir / "log.jsonl").is_file()]
            if done:
                runs.append((row.label, done[0].run_dir))
        return runs


class RowsKind(TableKind):
    pass


class EnsembleKind(TableKind):
    name = "ensemble"
    summary = "trains the seeds, ensembles them"

    def select(self, ctx: AggregateContext, row: Row, done: list[Job]) -> list[Job]:
        if row.member is None or not done:
            return done
        first = ctx.spec.metrics[0]
        scored = [(m.metrics[first], j.seed, j) for j, m in ((j, j.metrics()) for j in done)
                  if m is not None and first in m.metrics]
        if not scored:
            return []
        pick = min if row.member == "best" else max
        return [pick(scored, key=lambda t: (t[0], t[1]))[2]]

    def fill(self, ctx: AggregateContext, row: Row, result: RowResult, done: list[Job]) -> None:
        if row.member is not None:
            super().fill(ctx, row, result, done)
            result.label = f"{row.label} (seed {done[0].seed})"
            result.conditional = True  # one of the reference's own seeds
            result.no_verdict = {m: f"the {row.member} seed on this split"
                                 for m in ctx.spec.metrics}
            return
        if not row.ensemble:
            super().fill(ctx, row, result, done)
            return
        if len(done) < 2:
            result.status = "pending (an ensemble needs 2+ finished seeds)"
            return
        knobs = ctx.spec.knobs
        scorer = _scorer(ctx)
        scored = scorer.score(done, "kmeans++", knobs.seed if knobs else 0)
        source = str(scorer.folder(done, "kmeans++", knobs.seed if knobs else 0))
        result.conditional = True  # built from the reference's seeds
        for m in ctx.spec.metrics:
            if m in scored["metrics"]:
                result.add_sample(m, 0, float(scored["metrics"][m]),
                                  _sample(scored, m, source))

    def curve_runs(self, ctx: AggregateContext) -> list[tuple[str, Path]]:
        """Every seed of the single-model row: the curves show the seed noise."""
        row = next((r for r in ctx.spec.rows if not r.ensemble and r.member is None
                    and any(j.trains for j in ctx.finished(r))), None)
        if row is None:
            return []
        return [(f"{row.label}, seed {j.seed}", j.run_dir)
                for j in sorted(ctx.finished(row), key=lambda j: j.seed)
                if j.trains and (j.run_dir / "log.jsonl").is_file()]

    def finish(self, ctx: AggregateContext, result: TableResult, stem: Path) -> list[Path]:
        from trajbench.experiments import ensemble_study as study

        row = next((r for r in ctx.spec.rows if r.ensemble), None)
        done = sorted(ctx.finished(row), key=lambda j: j.seed) if row is not None else []
        if row is None or len(done) < 2:
            return []
        scorer = _scorer(ctx)
        knobs = ctx.spec.knobs
        seed = knobs.seed if knobs else 0
        ensemble = scorer.score(done, "kmeans++", seed)["metrics"]
        headline: list[str] = [m for m in ("brier_min_fde_k6", "min_fde_k6")
                               if m in ctx.spec.metrics]
        per_job = _all_metrics(done)  # each metrics.json read once
        members = {m: [float(x.metrics[m]) for x in per_job] for m in ctx.spec.metrics}
        noise = [study.SeedNoise(m, members[m], float(ensemble[m])) for m in ctx.spec.metrics]
        pooled = scorer.pooled_oracle(done)
        ensemble_row = next((r for r in result.rows if r.label == row.label), None)
        gains = dict(ensemble_row.vs_reference) if ensemble_row is not None else {}
        result.sections.append(study.seed_noise_markdown(noise, [j.seed for j in done], pooled,
                                                         gains=gains))
        result.extra["seed_noise"] = [n.to_dict() for n in noise]
        result.extra["pooled_candidates_min_fde"] = pooled
        floor_row = next((r for r in result.rows if r.predictor == "constant_velocity"), None)
        floor: dict[str, float] = {m: v for m in headline
                 if floor_row is not None and (v := floor_row.mean(m)) is not None}
        figures = []
        if knobs is not None:
            cells = study.knob_study(scorer, done, knobs, ctx.spec.metrics)
            result.sections.append(study.knob_markdown(cells, headline, floor, knobs.seed))
            result.extra["knobs"] = [vars(c) for c in cells]
            png = study.knob_plot(
                cells, headline, floor, knobs.seed, stem.parent / f"{stem.name}-knobs.png",
                f"{ctx.spec.name}: ensemble knobs, {ctx.source.dataset}, mean ± std over "
                f"subsets of {len(done)} seeds")
            if png is not None:
                figures.append(png)
        check = study.submission_check(scorer, done, ctx.spec.split)
        result.sections.append(study.submission_markdown(check, ctx.spec.split))
        result.extra["submission"] = check
        return figures


def _scorer(ctx: AggregateContext) -> Any:
    from trajbench.experiments.ensemble_study import EnsembleScorer

    if "scorer" not in ctx.cache:
        ctx.cache["scorer"] = EnsembleScorer(ctx.source, ctx.workdir, ctx.progress)
    return ctx.cache["scorer"]


class HardSamplesKind(TableKind):
    name = "hard_samples"

    def check(self, spec: TableSpec) -> str | None:
        labels = [r.label for r in spec.rows]
        if spec.rank_by not in labels:
            return f"rank_by {spec.rank_by!r} must be one of the rows {labels}"
        if spec.reference == spec.rank_by:
            return (f"reference {spec.reference!r} is the ranking row: its own errors chose the "
                    f"subsets, so a difference from it on them is biased (regression to the "
                    f"mean); name another row")
        return None

    def describe(self, spec: TableSpec) -> str:
        return f"ranks scenes by {spec.rank_by}"

    def fill(self, ctx: AggregateContext, row: Row, result: RowResult, done: list[Job]) -> None:

        ranked = _ranking_subsets(ctx)
        if ranked is None:
            result.status = f"pending (needs the {ctx.spec.rank_by} runs to rank scenes)"
            return
        ids, subsets = ranked
        for job, metrics in _job_metrics(done):
            values = metrics.aligned(ids)
            whole = ScenarioValues.of_means(ids, values)
            result.add_sample("min_fde_k6", job.seed, float(values.mean()), whole)
            for p, idx in subsets.items():
                key = f"min_fde_k6_top{p:g}pct"
                chosen = idx.numpy()
                result.add_sample(key, job.seed, float(values[chosen].mean()),
                                  ScenarioValues.of_means(ids[chosen], values[chosen]))
                if row.label == ctx.spec.rank_by:  # its own errors chose these scenes
                    result.no_verdict[key] = "its own errors chose these scenes"

    def finish(self, ctx: AggregateContext, result: TableResult, stem: Path) -> list[Path]:
        """The subsets ranked by every row's own per-scene minFDE6 (first seed), beside the
        ranking row's: the difference is what selecting on a row's own errors adds to it."""
        from tabulate import tabulate

        from trajbench.metrics.hardest import hardest_subsets

        ranked = _ranking_subsets(ctx)
        if ranked is None:
            return []
        ids, by_ranker = ranked
        lines, data = [], {}
        for row in ctx.spec.rows:
            mine = _all_metrics(ctx.finished(row))
            if not mine:
                continue
            values = mine[0].aligned(ids)
            own = hardest_subsets(values, ids.tolist(), ctx.spec.percents)
            cells, entry = [row.label], {}
            for p in ctx.spec.percents:
                on_own = float(values[own[p].numpy()].mean())
                on_ranker = float(values[by_ranker[p].numpy()].mean())
                entry[f"top{p:g}pct"] = {"own_ranking": on_own, "ranked_by": on_ranker}
                cells.append(f"{on_own:.3f} / {on_ranker:.3f}")
            lines.append(cells)
            data[row.label] = entry
        headers = ["row"] + [f"top {p:g}%: own / {ctx.spec.rank_by}" for p in ctx.spec.percents]
        sizes = ", ".join(f"top {p:g} % = {len(by_ranker[p])}" for p in ctx.spec.percents)
        result.extra["subset_sizes"] = {f"top{p:g}pct": len(by_ranker[p])
                                        for p in ctx.spec.percents}
        result.sections.append("\n".join([
            f"**Subset sizes** (scenes, of {len(ids)}): {sizes}. Means over so few scenes are "
            f"noisy: the Δ column's intervals (bootstrapped on each subset's own scenes) say "
            f"which differences they resolve, and the ranking row gets no verdict on them.",
            "",
            "## The same subsets ranked by each row's own errors", "",
            f"Each cell: mean minFDE6 over the row's own hardest k % of scenes (ranked by its own "
            f"per-scene minFDE6, first seed) / over the {ctx.spec.rank_by} ranking used above. "
            f"For {ctx.spec.rank_by} the two are the same; for the others the gap is the "
            f"selection effect that the ranking row's numbers carry and theirs do not.", "",
            tabulate(lines, headers=headers, tablefmt="github", disable_numparse=True)]))
        result.extra["own_ranking"] = data
        return []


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


def _ranking_subsets(ctx: AggregateContext) -> tuple[np.ndarray, dict[float, Any]] | None:
    """``(scenario ids [S] sorted, {percent: indices of the hardest scenes}`` by the ``rank_by``
    row's per-scene minFDE6 (mean over its seeds); None while that row has no finished run."""
    from trajbench.metrics.hardest import hardest_subsets

    assert ctx.spec.rank_by is not None  # HardSamplesKind.check() guarantees it
    selectors = _all_metrics(ctx.finished(ctx.spec.row(ctx.spec.rank_by)))
    if not selectors:
        return None
    ids = np.sort(selectors[0].per_scenario("min_fde_k6")[0])
    ranking = np.mean([m.aligned(ids) for m in selectors], axis=0)
    return ids, hardest_subsets(ranking, ids.tolist(), ctx.spec.percents)


KINDS: dict[str, TableKind] = {k.name: k for k in (RowsKind(), EnsembleKind(),
                                                    HardSamplesKind(), EfficiencyKind())}


def _job_metrics(done: list[Job]) -> list[tuple[Job, EvalMetrics]]:
    """``(job, its metrics)`` of the finished jobs, each metrics.json read once."""
    return [(j, m) for j, m in ((j, j.metrics()) for j in done) if m is not None]


def _all_metrics(done: list[Job]) -> list[EvalMetrics]:
    return [m for _, m in _job_metrics(done)]


def _sample(scores: dict[str, Any], metric: str, source: str) -> ScenarioValues | str | None:
    """The run sample of `metric` (`trajbench.evaluation.statistics.scenario_values`), None
    when the scores hold no per-scenario values of it, and the one-line reason when they do
    not reproduce the overall number (an interval of the wrong values would be plausible and
    wrong: the row keeps its number and says why it has no interval)."""
    from trajbench.evaluation.statistics import (
        StatisticsError,
        has_scenario_values,
        scenario_values,
    )

    if not has_scenario_values(scores, metric):
        return None
    try:
        return scenario_values(scores, metric, source)
    except StatisticsError as exc:
        return str(exc)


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
