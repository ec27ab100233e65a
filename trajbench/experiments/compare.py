"""`trajbench compare`: your predictors beside DGFNet and the baselines, same data and protocol.

A comparison is an ad-hoc table of kind ``efficiency`` (accuracy, parameters, batch-1 latency),
one row per predictor, run by the same machinery as `trajbench reproduce` (jobs found again by
config hash, mean and standard deviation over seeds). Two breakdowns show where a model wins or
loses:

* **by difficulty**: minFDE6 per bin of the model-free constant-velocity error of the focal
  agent (`trajbench.metrics.constant_velocity_error`; the bins of the metric core);
* **hardest scenes**: mean minFDE6 over the top 1-5 % of scenes ranked by that same
  constant-velocity error (oracle-free, so no model is favoured by regression to the mean).

Written to ``leaderboards/results/compare-<dataset>-<scale>.md`` and ``.json``, with
side-by-side scene plots of the same scenes (the hardest by constant-velocity error) for every
predictor, ``compare-<dataset>-<scale>-scene-<i>.png``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from tabulate import tabulate

from trajbench.experiments.reproduce import ReproduceSetup, _aligned, _job_metrics, reproduce
from trajbench.experiments.specs import Job, Row, TableSpec
from trajbench.experiments.tables import TableResult

#: rows every comparison gets unless ``--no-defaults``
DEFAULT_PREDICTORS = ("constant_velocity", "lanegcn", "dgfnet")
METRICS = ("brier_min_fde_k6", "min_ade_k6", "min_fde_k6", "miss_k6", "min_fde_k1",
           "parameters", "latency_b1_ms")
PERCENTS = (1, 2, 3, 4, 5)


def compare_spec(predictors: Sequence[str], with_defaults: bool = True) -> TableSpec:
    """The comparison table: the given registry names, then the defaults not already listed."""
    from trajbench.registry import PREDICTORS

    names = list(dict.fromkeys(predictors))
    if with_defaults:
        names += [n for n in DEFAULT_PREDICTORS if n not in names]
    if not names:
        raise ValueError("compare needs at least one predictor")
    for name in names:
        PREDICTORS.get(name)  # unknown names fail here, with the registry's message
    return TableSpec(
        name="compare", title="Predictor comparison", kind="efficiency", split="val",
        metrics=METRICS, rows=tuple(Row(label=n, predictor=n) for n in names),
    )


def breakdowns(spec: TableSpec, jobs: list[Job], result: TableResult) -> None:
    """Add the by-difficulty and hardest-scenes sections (Markdown and JSON) to `result`."""
    by_row = {row.label: [j for j in jobs if j.serves(row) and _job_metrics(j)]
              for row in spec.rows}
    by_row = {label: done for label, done in by_row.items() if done}
    if not by_row:
        return
    result.extra["by_difficulty"] = _by_difficulty(by_row)
    result.extra["hardest_by_cv_error"] = _hardest(by_row)
    bins = sorted({b for row in result.extra["by_difficulty"].values() for b in row})
    table = [[label] + [_cell(row.get(b)) for b in bins]
             for label, row in result.extra["by_difficulty"].items()]
    result.sections.append(
        "## minFDE6 by difficulty (constant-velocity error of the focal agent, m)\n\n"
        + tabulate(table, headers=["predictor"] + [f"{b} (n={_count(by_row, b)})" for b in bins],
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


def _cell(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def _count(by_row: dict[str, list[Job]], label: str) -> int:
    job = next(iter(by_row.values()))[0]
    metrics = _job_metrics(job)
    return int(metrics[metrics["protocol"]]["breakdowns"]["difficulty"][label]["n"])


def _by_difficulty(by_row: dict[str, list[Job]]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for label, done in by_row.items():
        cells: dict[str, list[float]] = {}
        for job in done:
            metrics = _job_metrics(job)
            bins = metrics[metrics["protocol"]]["breakdowns"]["difficulty"]
            for bin_label, stats in bins.items():
                cells.setdefault(bin_label, []).append(float(stats["min_fde_k6"]))
        out[label] = {b: float(np.mean(v)) for b, v in cells.items()}
    return out


def _hardest(by_row: dict[str, list[Job]]) -> dict:
    from trajbench.metrics.hardest import hardest_subsets

    first = next(iter(by_row.values()))[0]
    metrics = _job_metrics(first)
    per = metrics[metrics["protocol"]]["per_scenario"]
    ids = np.sort(np.asarray(per["scenario_ids"]))
    cv_error = _aligned(first, ids, "cv_fde")
    subsets = hardest_subsets(cv_error, ids, PERCENTS)
    sizes = {"all": len(ids), **{f"top {p}%": len(idx) for p, idx in subsets.items()}}
    rows = {}
    for label, done in by_row.items():
        values = np.mean([_aligned(j, ids) for j in done], axis=0)
        mean = {"all": float(values.mean())}
        mean.update({f"top {p}%": float(values[idx.numpy()].mean()) for p, idx in subsets.items()})
        rows[label] = {"mean": mean}
    return {"ranked_by": "cv_fde", "sizes": sizes, "rows": rows}


def scene_plots(spec: TableSpec, jobs: list[Job], source, result: TableResult,
                setup: ReproduceSetup, n_scenes: int = 2) -> None:
    """Plot the `n_scenes` hardest scenes (by constant-velocity error) with every finished row's
    predictions side by side; adds the figure links to the Markdown."""
    from trajbench.evaluation.store import PredictionStore
    from trajbench.plots import load_scenario, plot_scene
    from trajbench.registry import DATASETS

    done = [(row.label, next(j for j in jobs if j.serves(row))) for row in spec.rows]
    done = [(label, job) for label, job in done if _job_metrics(job)]
    hard = result.extra.get("hardest_by_cv_error")
    if not done or not hard:
        return
    metrics = _job_metrics(done[0][1])
    per = metrics[metrics["protocol"]]["per_scenario"]
    order = np.argsort(-np.asarray(per["cv_fde"], dtype=np.float64), kind="stable")
    ids = [str(per["scenario_ids"][i]) for i in order[:n_scenes]]
    stores = [PredictionStore.read(job.store) for _, job in done]
    adapter = DATASETS.get(source.dataset).build(**source.options)
    stem = f"{spec.name}-{setup.dataset}-{setup.scale.name}"
    links = []
    for i, scenario in enumerate(ids):
        scene = load_scenario(adapter, source.root, spec.split, scenario, progress=False)
        out = plot_scene(scene, stores, setup.results_dir / f"{stem}-scene-{i}.png",
                         labels=[label for label, _ in done], tracks="focal")
        links.append(f"![{scenario}]({out.name})")
    result.extra["scene_plots"] = [f"{stem}-scene-{i}.png" for i in range(len(ids))]
    result.sections.append("## The same scenes, side by side (hardest by constant-velocity "
                           "error)\n\n" + "\n\n".join(links))


def compare(predictors: Sequence[str], setup: ReproduceSetup, with_defaults: bool = True):
    """Train and evaluate every pending row, write the comparison; returns (result, md, json)."""
    spec = compare_spec(predictors, with_defaults)

    def finish(spec, jobs, source, result):
        breakdowns(spec, jobs, result)
        scene_plots(spec, jobs, source, result, setup)

    return reproduce(spec, setup, finish=finish)
