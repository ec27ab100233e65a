"""`trajbench compare`: your predictors beside DGFNet and the baselines, same data and protocol.

A comparison is an ad-hoc table of kind ``efficiency`` (accuracy, parameters, batch-1 latency),
one row per predictor, run by the same machinery as `trajbench reproduce` (jobs found again by
config hash, mean and standard deviation over seeds). Two breakdowns show where a model wins or
loses:

* **by difficulty**: minFDE6 per bin of the model-free constant-velocity error of the focal
  agent (`trajbench.metrics.constant_velocity_error`; the bins of the metric core);
* **hardest scenes**: mean minFDE6 over the top 1-5 % of scenes ranked by that same
  constant-velocity error (oracle-free, so no model is favoured by regression to the mean).

Written to ``WORKDIR/results/compare-<dataset>-<scale>.md`` and ``.json``, with
side-by-side scene plots of the same scenes (the hardest by constant-velocity error) for every
predictor, ``compare-<dataset>-<scale>-scene-<i>.png``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from tabulate import tabulate

from trajbench.evaluation.results import EvalMetrics
from trajbench.evaluation.statistics import LEVEL
from trajbench.experiments.jobs import Job
from trajbench.experiments.kinds import AggregateContext
from trajbench.experiments.launchers import Launcher
from trajbench.experiments.reproduce import ReproduceSetup, reproduce
from trajbench.experiments.specs import Row, TableSpec
from trajbench.experiments.tables import TableResult
from trajbench.experiments.verdicts import comparison_family, holm_line

#: rows every comparison gets unless ``--no-defaults``
DEFAULT_PREDICTORS = ("constant_velocity", "lanegcn", "dgfnet")
METRICS = ("brier_min_fde_k6", "min_ade_k6", "min_fde_k6", "miss_k6", "min_fde_k1",
           "parameters", "latency_b1_ms")
PERCENTS = (1, 2, 3, 4, 5)


def compare_spec(predictors: Sequence[str], with_defaults: bool = True,
                 reference: str | None = None) -> TableSpec:
    """The comparison table: the given registry names, then the defaults not already listed;
    `reference` (a row, i.e. a registry name; default ``dgfnet`` when it is a row, else the
    first predictor) is the row every other row is compared with."""
    from trajbench.registry import PREDICTORS

    names = list(dict.fromkeys(predictors))
    if with_defaults:
        names += [n for n in DEFAULT_PREDICTORS if n not in names]
    if not names:
        raise ValueError("compare needs at least one predictor")
    for name in names:
        PREDICTORS.get(name)  # unknown names fail here, with the registry's message
    if reference is None:
        reference = "dgfnet" if "dgfnet" in names else names[0]
    elif reference not in names:
        raise ValueError(f"--reference {reference!r} is not one of the compared predictors "
                         f"({', '.join(names)})")
    return TableSpec(
        name="compare", title="Predictor comparison", kind="efficiency", split="val",
        metrics=METRICS, rows=tuple(Row(label=n, predictor=n) for n in names),
        reference=reference,
    )


def breakdowns(ctx: AggregateContext, result: TableResult) -> None:
    """Add the by-difficulty and hardest-scenes sections (Markdown and JSON) to `result`."""
    by_row = {row.label: _finished_metrics(ctx, row) for row in ctx.spec.rows}
    by_row = {label: done for label, done in by_row.items() if done}
    if not by_row:
        return
    result.extra["by_difficulty"] = _by_difficulty(by_row)
    result.extra["hardest_by_cv_error"] = _hardest(by_row)
    bins = sorted({b for row in result.extra["by_difficulty"].values() for b in row})
    counts = next(iter(by_row.values()))[0].breakdown("difficulty")
    table = [[label] + [_cell(row.get(b)) for b in bins]
             for label, row in result.extra["by_difficulty"].items()]
    result.sections.append(
        "## minFDE6 by difficulty (constant-velocity error of the focal agent, m)\n\n"
        + tabulate(table, headers=["predictor"] + [f"{b} (n={int(counts[b]['n'])})"
                                                   for b in bins],
                   tablefmt="github", disable_numparse=True)
    )
    hard = result.extra["hardest_by_cv_error"]
    keys = ["all"] + [f"top {p}%" for p in PERCENTS]
    table = [[label] + [_cell(row["mean"].get(k)) for k in keys]
             for label, row in hard["rows"].items()]
    result.sections.append(
        "## minFDE6 on the hardest scenes (ranked by constant-velocity error)\n\n"
        + tabulate(table, headers=["predictor"] + [f"{k} (n={hard['sizes'][k]})" for k in keys],
                   tablefmt="github", disable_numparse=True)
    )


def _finished_metrics(ctx: AggregateContext, row: Row) -> list[EvalMetrics]:
    return [m for m in (j.metrics() for j in ctx.finished(row)) if m is not None]


def _cell(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def _by_difficulty(by_row: dict[str, list[EvalMetrics]]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for label, done in by_row.items():
        cells: dict[str, list[float]] = {}
        for metrics in done:
            for bin_label, stats in metrics.breakdown("difficulty").items():
                cells.setdefault(bin_label, []).append(float(stats["min_fde_k6"]))
        out[label] = {b: float(np.mean(v)) for b, v in cells.items()}
    return out


def _hardest(by_row: dict[str, list[EvalMetrics]]) -> dict:
    from trajbench.metrics.hardest import hardest_subsets

    first = next(iter(by_row.values()))[0]
    ids = np.sort(first.per_scenario("min_fde_k6")[0])
    cv_error = first.aligned(ids, "cv_fde")
    subsets = hardest_subsets(cv_error, ids.tolist(), PERCENTS)
    sizes = {"all": len(ids), **{f"top {p}%": len(idx) for p, idx in subsets.items()}}
    rows = {}
    for label, done in by_row.items():
        values = np.mean([m.aligned(ids) for m in done], axis=0)
        mean = {"all": float(values.mean())}
        mean.update({f"top {p}%": float(values[idx.numpy()].mean()) for p, idx in subsets.items()})
        rows[label] = {"mean": mean}
    return {"ranked_by": "cv_fde", "sizes": sizes, "rows": rows}


def scene_plots(ctx: AggregateContext, result: TableResult, setup: ReproduceSetup,
                n_scenes: int = 2) -> None:
    """Plot the `n_scenes` hardest scenes (by constant-velocity error) with every finished row's
    predictions side by side; adds the figure links to the Markdown."""
    from trajbench.evaluation.store import PredictionStore
    from trajbench.plots import load_scenario, plot_scene
    from trajbench.registry import build_adapter

    done: list[tuple[str, Job]] = []
    for row in ctx.spec.rows:
        finished = ctx.finished(row)
        if finished:
            done.append((row.label, finished[0]))
    hard = result.extra.get("hardest_by_cv_error")
    if not done or not hard:
        return
    first = done[0][1].metrics()
    assert first is not None  # finished jobs have metrics
    scenario_ids, cv_error = first.per_scenario("cv_fde")
    order = np.argsort(-cv_error, kind="stable")
    ids = [str(scenario_ids[i]) for i in order[:n_scenes]]
    stores = [PredictionStore.read(job.store) for _, job in done]
    adapter = build_adapter(ctx.source.dataset, ctx.source.options)
    stem = setup.stem(ctx.spec.name)
    links = []
    for i, scenario in enumerate(ids):
        scene = load_scenario(adapter, ctx.source.root, ctx.spec.split, scenario,
                              progress=False)
        out = plot_scene(scene, stores, setup.results_dir / f"{stem}-scene-{i}.png",
                         labels=[label for label, _ in done], tracks="focal")
        links.append(f"![{scenario}]({out.name})")
    result.extra["scene_plots"] = [f"{stem}-scene-{i}.png" for i in range(len(ids))]
    result.sections.append("## The same scenes, side by side (hardest by constant-velocity "
                           "error)\n\n" + "\n\n".join(links))


#: the metrics whose verdicts the printed summary lists
SUMMARY_METRICS = ("brier_min_fde_k6", "min_fde_k6", "min_ade_k6", "miss_k6")


def verdict_summary(result: TableResult) -> str:
    """The verdicts of every row against the reference, for the terminal: one line per row,
    ``metric Δ [low, high] verdict`` for `SUMMARY_METRICS`."""
    from trajbench.experiments.tables import metric_label

    if result.reference is None:
        return "No verdicts: the reference row has no finished evaluation."
    lines = [f"Against {result.reference} (row - {result.reference}; 95 % intervals, lower is "
             f"better):"]
    for row in result.rows:
        if row.label == result.reference:
            continue
        cells = [f"{metric_label(m)} {row.vs_reference[m].describe()}"
                 for m in SUMMARY_METRICS if m in row.vs_reference]
        lines.append(f"  {row.label}: " + ("; ".join(cells) if cells else "no finished runs"))
    family = comparison_family(result)
    if len(family) > 1:
        level = float(result.extra.get("statistics", {}).get("level", LEVEL))
        lines.append(holm_line(family, level).replace("**", ""))
    return "\n".join(lines)


def compare(predictors: Sequence[str], setup: ReproduceSetup, with_defaults: bool = True,
            launcher: Launcher | None = None, aggregate_only: bool = False,
            reference: str | None = None):
    """Train and evaluate every pending row, write the comparison; returns (result, md, json).
    Every row is compared with `reference` (`compare_spec`)."""
    spec = compare_spec(predictors, with_defaults, reference)

    def finish(ctx: AggregateContext, result: TableResult) -> None:
        breakdowns(ctx, result)
        scene_plots(ctx, result, setup)

    return reproduce(spec, setup, aggregate_only=aggregate_only, finish=finish,
                     launcher=launcher)
