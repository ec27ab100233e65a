"""Result tables: our numbers beside the published ones, as Markdown (tabulate) and JSON.

A `TableResult` holds one `RowResult` per spec row: per metric the mean and sample standard
deviation (ddof 1; none for one seed) over seeds, the number of seeds, the published value and
the difference ``ours - paper``, and, once `trajbench.experiments.verdicts.add_statistics` has
run, the row's difference from the table's reference row with its 95 % interval and verdict.
The Markdown file starts with a header saying what was run (dataset, scale, seeds, epochs,
hardware, git revision, date) and, unless the scale is the paper's protocol on the paper's
dataset, plainly that the numbers are not comparable with the paper.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from tabulate import tabulate

from trajbench.evaluation.results import dumps_strict
from trajbench.evaluation.statistics import Interval, ScenarioValues, seed_summary
from trajbench.io import atomic_write_text

#: how metric names appear in table headers
METRIC_LABELS = {
    "brier_min_fde_k6": "brier-minFDE6",
    "min_ade_k6": "minADE6",
    "min_fde_k6": "minFDE6",
    "miss_k6": "MR6",
    "min_ade_k1": "minADE1",
    "min_fde_k1": "minFDE1",
    "dac_k6": "DAC",
    "parameters": "params",
    "latency_b1_ms": "latency b1 (ms)",
}


def metric_label(name: str) -> str:
    if name.startswith("min_fde_k6_top") and name.endswith("pct"):
        return f"minFDE6 top {name[len('min_fde_k6_top'):-3]}%"
    return METRIC_LABELS.get(name, name)


@dataclass
class RowResult:
    """One row: ``values {metric: [per-seed values]}`` and the published numbers."""

    label: str
    predictor: str
    values: dict[str, list[float]] = field(default_factory=dict)
    published: dict[str, float] = field(default_factory=dict)
    published_source: str | None = None
    status: str = "done"  # "done" | "pending ..." | "failed: <reason> (traceback: <file>)"
    #: the traceback of a failed job (JSON only; the Markdown shows `status`)
    error: str | None = None
    #: trained rows: validation minFDE6 after the first and the last epoch (mean over seeds)
    learning: tuple[float, float] | None = None
    #: per metric, each seed's per-scenario values (``{metric: {seed: ScenarioValues}}``), what
    #: the intervals resample; not written (the run folders hold them)
    samples: dict[str, dict[int, ScenarioValues]] = field(default_factory=dict, repr=False)
    #: this row's seed noise is not measured apart from the reference's: it is compared on the
    #: scenarios only, conditional on the seeds that ran (an ensemble of the reference's seeds,
    #: one of its members)
    conditional: bool = False
    #: the row's jobs train (False: a parameter-free row, evaluated once: no seeds to count)
    trained: bool = True
    #: per metric, ``value - reference value`` with its interval (`verdicts.add_statistics`)
    vs_reference: dict[str, Interval] = field(default_factory=dict)
    #: per metric, the interval of this row's own value (`verdicts.add_statistics`)
    intervals: dict[str, Interval] = field(default_factory=dict)
    #: per metric, why this row gets no verdict against the reference (it was selected on
    #: these data: the hard-samples ranking row on its subsets, an ensemble's best / worst seed)
    no_verdict: dict[str, str] = field(default_factory=dict)
    #: per metric, why its intervals could not be computed (one line each, under the table)
    statistics_errors: dict[str, str] = field(default_factory=dict)

    def mean(self, metric: str) -> float | None:
        v = self.values.get(metric)
        return None if not v else float(sum(v) / len(v))

    def std(self, metric: str) -> float | None:
        """The sample standard deviation (ddof 1) over seeds; None for fewer than 2 seeds."""
        v = self.values.get(metric)
        if not v or len(v) < 2:
            return None
        m = sum(v) / len(v)
        return float(math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1)))

    def add_sample(self, metric: str, seed: int, value: float,
                   sample: ScenarioValues | str | None) -> None:
        """One seed's value of `metric` and, where it has them, its per-scenario values (a
        string: why they cannot be used, kept in `statistics_errors`)."""
        self.values.setdefault(metric, []).append(float(value))
        if isinstance(sample, str):
            self.statistics_errors[metric] = sample
        elif sample is not None:
            self.samples.setdefault(metric, {})[seed] = sample


@dataclass
class TableResult:
    """A finished (or partly finished) table."""

    table: str
    title: str
    metrics: list[str]
    rows: list[RowResult]
    header: dict[str, Any]
    #: extra Markdown sections (e.g. breakdowns) and their data, appended to both files
    sections: list[str] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    #: the row every other row is compared with (its label; None: no comparisons)
    reference: str | None = None
    #: the lines under the table: seed spread, minimum detectable difference, unresolved gaps
    statistics_lines: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        out = {"table": self.table, "title": self.title, "metrics": self.metrics,
               "header": self.header, "reference": self.reference, "rows": [], **self.extra}
        for r in self.rows:
            row = {k: v for k, v in asdict(r).items()
                   if k not in ("samples", "vs_reference", "intervals")}  # (own keys below)
            row["mean"] = {m: r.mean(m) for m in self.metrics}
            row["std"] = {m: r.std(m) for m in self.metrics}
            row["std_ddof"] = 1
            row["seed_summary"] = {m: seed_summary(r.values[m]).to_dict()
                                   for m in self.metrics if r.values.get(m)}
            row["seeds"] = {m: sorted(r.samples[m]) for m in self.metrics if m in r.samples}
            row["interval"] = {m: i.to_dict() for m, i in r.intervals.items()}
            row["vs_reference"] = {m: i.to_dict() for m, i in r.vs_reference.items()}
            means = {m: r.mean(m) for m in self.metrics}
            row["difference"] = {
                m: mean - r.published[m]
                for m, mean in means.items()
                if mean is not None and m in r.published
            }
            out["rows"].append(row)
        return out


def _fmt(value: float | None, metric: str) -> str:
    if value is None:
        return "-"
    if metric == "parameters":
        return f"{value:,.0f}"
    if metric.startswith("latency"):
        return f"{value:.1f}"
    return f"{value:.3f}"


def _with_paper(result: TableResult) -> set[str]:
    """Metrics for which at least one row has a published value (they get paper/Δ columns)."""
    return {m for m in result.metrics if any(m in r.published for r in result.rows)}


def markdown_rows(result: TableResult) -> list[list[str]]:
    """One list of cells per row: label, then ours (± std) and, for metrics with published
    numbers, the paper's value and the difference; then the learning curve and the status."""
    lines = []
    with_paper = _with_paper(result)
    compared = _compared(result)
    seeds = result.header.get("seeds")
    for r in result.rows:
        cells = [r.label]
        for m in result.metrics:
            mean, std = r.mean(m), r.std(m)
            ours = _fmt(mean, m)
            n = len(r.values.get(m, []))
            if mean is not None and std is not None:
                ours += f" ± {_fmt(std, m)}"
            if (mean is not None and seeds is not None and n != seeds and r.trained
                    and not r.conditional):
                ours += f" (n={n})"
            paper = r.published.get(m)
            diff = None if mean is None or paper is None else mean - paper
            sign = "" if diff is None or diff < 0 else "+"
            cells.append(ours)
            if m in with_paper:
                cells += [_fmt(paper, m), "-" if diff is None else sign + _fmt(diff, m)]
            if m in compared:
                cells.append(_vs_reference_cell(result, r, m))
        cells.append("-" if r.learning is None else f"{r.learning[0]:.2f} → {r.learning[1]:.2f}")
        cells.append(r.status)
        lines.append(cells)
    return lines


def _compared(result: TableResult) -> set[str]:
    """Metrics for which some row has a difference from the reference row (they get a
    "Δ vs reference" column)."""
    return {m for m in result.metrics if any(m in r.vs_reference for r in result.rows)}


def _vs_reference_cell(result: TableResult, row: RowResult, metric: str) -> str:
    if row.label == result.reference:
        return "reference"
    if metric in row.no_verdict:
        return f"no verdict ({row.no_verdict[metric]})"
    if metric in row.statistics_errors:
        return "not computable (see below)"
    interval = row.vs_reference.get(metric)
    return "-" if interval is None else interval.describe(3)


def to_markdown(result: TableResult) -> str:
    """The results file: title, header, warning, table (tabulate, GitHub flavour), the
    statistics lines, sources."""
    h = result.header
    headers = ["row"]
    with_paper = _with_paper(result)
    compared = _compared(result)
    for m in result.metrics:
        label = metric_label(m)
        headers += [f"{label} ours", f"{label} paper", "Δ"] if m in with_paper else [label]
        if m in compared:
            headers.append(f"{label} Δ vs {result.reference} (95 % CI)")
    headers += ["val minFDE6 first → last epoch", "status"]
    lines = [f"# {result.title}", ""]
    if not h.get("comparable_with_paper"):
        lines += [
            f"> **Not comparable with the paper.** This is a `{h['scale']}` run on "
            f"`{h['dataset']}` ({h.get('data_note', '')}); the paper's numbers are AV1 results "
            "of the full 50-epoch protocol. Use it to check that the pipeline runs and learns.",
            "",
        ]
    lines += [f"- **{k}**: {v}" for k, v in h.items()
              if k != "comparable_with_paper" and v is not None]
    for metric in FLOOR_METRICS:
        floor = floor_summary(result, metric)
        if floor:
            lines += ["", floor]
    lines += ["", tabulate(markdown_rows(result), headers=headers, tablefmt="github",
                           disable_numparse=True), ""]
    for line in result.statistics_lines:
        lines += [line, ""]
    sources = sorted({(r.label, r.published_source) for r in result.rows if r.published_source})
    if sources:
        lines += ["Published numbers:", ""] + [f"- {label}: {src}" for label, src in sources]
        lines.append("")
    lines.append("Ours: mean ± sample std (ddof 1) over the seeds (n = the header's seeds unless "
                 "a cell says otherwise); Δ = ours − paper.")
    for section in result.sections:
        lines += ["", section]
    return "\n".join(lines) + "\n"


#: the metrics on which the results file counts the learned rows that beat constant velocity
FLOOR_METRICS = ("min_fde_k6", "brier_min_fde_k6")


def floor_summary(result: TableResult, metric: str = "min_fde_k6") -> str | None:
    """How many learned rows beat the constant-velocity floor on `metric` (if both are there)."""
    floor = next((r for r in result.rows if r.predictor == "constant_velocity"), None)
    floor_mean = floor.mean(metric) if floor is not None else None
    if floor is None or floor_mean is None:
        return None
    learned = [(r, mean) for r in result.rows
               if r is not floor and (mean := r.mean(metric)) is not None]
    if not learned:
        return None
    better = [r.label for r, mean in learned if mean < floor_mean]
    text = (f"**Learned rows beating the constant-velocity floor on {metric_label(metric)} "
            f"({floor_mean:.3f}): {len(better)} of {len(learned)}**")
    return text + (f" ({', '.join(better)})." if better else ".")


def write_table(result: TableResult, out_dir: Path, stem: str) -> tuple[Path, Path]:
    """Write ``<stem>.md`` and ``<stem>.json`` atomically; returns both paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    md, js = out_dir / f"{stem}.md", out_dir / f"{stem}.json"
    atomic_write_text(md, to_markdown(result))
    atomic_write_text(js, dumps_strict(result.to_json(), indent=1))  # strict JSON
    return md, js

