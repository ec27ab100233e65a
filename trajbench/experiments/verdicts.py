"""Intervals and verdicts of a results table: `trajbench.evaluation.statistics` applied to rows.

`add_statistics` gives every row with per-scenario values, per metric, the interval of its own
value and, unless it is the table's reference row (declared in the table spec), its difference
from the reference with a 95 % interval and a verdict (better / worse / not resolved); then it
writes the lines under the table: how the intervals are made, the seed spread, the minimum
detectable difference, which resolved verdicts survive Holm's correction over all the table's
verdicts, and for unresolved gaps the seeds that would resolve them. One
`Bootstrap` per scene count (the same seed) serves every row and metric, so each resample is
one draw of the val set for the whole table. Rows marked ``conditional`` (an ensemble of the
reference's seeds, one of its members) are compared on the scenarios only.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from trajbench.evaluation.statistics import (
    LEVEL,
    METHOD,
    POWER,
    RESAMPLES,
    Bootstrap,
    Interval,
    ScenarioValues,
    StatisticsError,
    compare_rows,
    holm_verdicts,
    published_check,
    row_interval,
    survives_holm,
)
from trajbench.experiments.tables import RowResult, TableResult, metric_label

#: the metrics whose verdicts get a line under the table (where the table has them)
HEADLINE = ("brier_min_fde_k6", "min_fde_k6")


def add_statistics(result: TableResult, reference: str | None, resamples: int = RESAMPLES,
                   seed: int = 0, level: float = LEVEL) -> None:
    """Fill ``intervals`` and ``vs_reference`` of every row of `result`, its
    ``statistics_lines`` and ``extra["statistics"]`` (module docstring). `reference`: the
    label of the reference row (None, or a row without values: own intervals only)."""
    boots: dict[int, Bootstrap] = {}

    def bootstrap(num_scenarios: int) -> Bootstrap:
        if num_scenarios not in boots:
            boots[num_scenarios] = Bootstrap(num_scenarios, resamples, seed, level)
        return boots[num_scenarios]

    ref = next((r for r in result.rows if r.label == reference), None)
    result.reference = reference if ref is not None and ref.samples else None
    groups: dict[int, list[list[ScenarioValues]]] = {}
    for row in result.rows:
        for seeds in row.samples.values():
            group = [seeds[s] for s in sorted(seeds)]
            groups.setdefault(group[0].num_scenarios, []).append(group)
    for size, listed in groups.items():
        bootstrap(size).precompute(listed)  # one pass over the weights per scene count
    for row in result.rows:
        for metric, seeds in row.samples.items():
            size = next(iter(seeds.values())).num_scenarios
            row.intervals[metric] = row_interval(seeds, bootstrap(size),
                                                 seed_level=not row.conditional)
            if ref is None or row is ref or metric not in ref.samples or \
                    metric in row.no_verdict:
                continue
            one_seed = row if len(seeds) == 1 else ref
            try:
                row.vs_reference[metric] = compare_rows(
                    seeds, ref.samples[metric], bootstrap(size), seed_level=not row.conditional,
                    borrow_seed_spread=one_seed.trained)
            except StatisticsError as exc:  # e.g. rows scored on different scenarios
                row.statistics_errors[metric] = str(exc)
    result.statistics_lines = statistics_lines(result, resamples, seed, level)
    result.extra["statistics"] = summary(result, resamples, seed, level)


def pooled_seed_std(rows: list[RowResult], metric: str) -> tuple[float, int] | None:
    """``(pooled sample std over seeds, rows pooled)`` of the rows with 2+ seeds of `metric`
    (``sqrt(sum (n - 1) s^2 / sum (n - 1))``); None without such rows."""
    num, den, used = 0.0, 0, 0
    for row in rows:
        values = row.values.get(metric, [])
        if len(values) >= 2 and row.trained and not row.conditional:
            num += float(np.var(values, ddof=1)) * (len(values) - 1)
            den += len(values) - 1
            used += 1
    return (math.sqrt(num / den), used) if den else None


def _range(values: list[float], digits: int = 3) -> str:
    lo, mid, hi = min(values), float(np.median(values)), max(values)
    if len(values) == 1 or math.isclose(lo, hi):
        return f"{mid:.{digits}f}"
    return f"{mid:.{digits}f} (median; {lo:.{digits}f}-{hi:.{digits}f})"


def _metrics(result: TableResult) -> list[str]:
    return [m for m in result.metrics if any(m in r.samples for r in result.rows)]


def _pooled(result: TableResult, metrics: list[str]) -> dict[str, tuple[float, int]]:
    """`pooled_seed_std` of the trained rows, per metric that has rows with 2+ seeds."""
    learned = [r for r in result.rows if r.trained]
    return {m: p for m in metrics if (p := pooled_seed_std(learned, m)) is not None}


def _mdds(result: TableResult, metric: str) -> list[float]:
    """The finite minimum detectable differences against the reference of the rows that are
    not conditional on the reference's seeds."""
    return [i.mdd for r in result.rows if (i := r.vs_reference.get(metric)) is not None
            and i.mdd is not None and math.isfinite(i.mdd) and not r.conditional]


def _seeds_text(result: TableResult) -> str:
    """The seeds the trained rows have: ``"3 seed(s) per row"``, or the range when a table is
    not complete (``"2-3 seeds per row (as each row's cells say)"``)."""
    counts = sorted({len(v) for r in result.rows if r.trained for v in r.values.values() if v})
    if not counts:
        return f"{result.header.get('seeds')} seed(s) per row"
    if len(counts) == 1:
        return f"{counts[0]} seed(s) per row"
    return f"{counts[0]}-{counts[-1]} seeds per row (as each row's cells say)"


def statistics_lines(result: TableResult, resamples: int, seed: int, level: float) -> list[str]:
    """The Markdown lines under the table (module docstring)."""
    metrics = _metrics(result)
    errors = [f"{r.label} {metric_label(m)}: {text}" for r in result.rows
              for m, text in r.statistics_errors.items()]
    if not metrics:
        return ["**Not compared**: " + "; ".join(errors) + "."] if errors else []
    pct = f"{100 * level:g} %"
    sizes = sorted({i.scenarios for r in result.rows for i in r.intervals.values()})
    scenes = " / ".join(str(s) for s in sizes)
    lines = [
        f"**Intervals.** {pct} intervals from a bootstrap over the {scenes} scored scenes "
        f"({resamples:,} resamples, seed {seed}; the same resamples for every row, so a "
        f"difference is paired scene by scene; percentile interval, expanded for small samples)"
        f" plus, for rows with 2+ seeds, a t-distributed seed level (rows with the same seeds "
        f"are paired seed by seed). A difference is **better** / **worse** when its whole "
        f"interval is below / above 0 (lower is better for every metric here), otherwise "
        f"**not resolved**: the data cannot tell the rows apart."]
    pooled = _pooled(result, metrics)
    if pooled:
        used = max(n for _, n in pooled.values())
        spread = ", ".join(f"{metric_label(m)} {std:.3f}" for m, (std, _) in pooled.items())
        lines.append(f"**Seed spread** (sample std over seeds, pooled over the {used} learned "
                     f"rows with 2+ seeds): {spread}.")
    else:
        lines.append("**Seed spread: not measured** (one seed per row): the intervals cover "
                     "scenario noise only, and another training seed can move a row by more "
                     "than they show.")
    if result.reference is None:
        return lines
    mdd = [f"{metric_label(m)} {_range(values)}" for m in metrics if (values := _mdds(result, m))]
    if mdd:
        lines.append(
            f"**Minimum detectable difference** against {result.reference} (the true gap "
            f"resolved in {100 * POWER:g} % of repeated experiments at {_seeds_text(result)} "
            f"and these scenes, if the spread stays as measured): " + "; ".join(mdd) + ".")
    headline = [m for m in HEADLINE if m in metrics] or metrics[:2]
    for m in headline:
        lines.append(_verdict_line(result, m))
    family = comparison_family(result)
    if family:
        lines.append(holm_line(family, level))
    unresolved = [_seeds_needed_text(r, m) for m in metrics for r in result.rows
                  if (i := r.vs_reference.get(m)) is not None and i.verdict == "not resolved"
                  and i.seeds_to_resolve is not None]
    if unresolved:
        lines.append("**Seeds that would resolve the open gaps** (an estimate: the seeds per "
                     "row at which the interval would be narrower than the measured gap, if "
                     "spread and gap stay as measured): " + "; ".join(unresolved) + ".")
    if result.header.get("comparable_with_paper"):
        lines.append(_paper_line(result))
    if errors:
        lines.append("**Not compared** (the number stands; its interval could not be "
                     "computed): " + "; ".join(errors) + ".")
    return lines


def _verdict_line(result: TableResult, metric: str) -> str:
    by: dict[str, list[str]] = {}
    for row in result.rows:
        interval = row.vs_reference.get(metric)
        if interval is not None:
            by.setdefault(interval.verdict, []).append(row.label)
    parts = [f"{verdict}: {', '.join(labels)}" for verdict, labels in by.items()]
    total = sum(len(v) for v in by.values())
    resolved = len(by.get("better", [])) + len(by.get("worse", []))
    return (f"**{metric_label(metric)} against {result.reference}: {resolved} of {total} rows "
            f"resolved** ({'; '.join(parts)}).")


def comparison_family(result: TableResult) -> list[tuple[RowResult, str, Interval]]:
    """Every verdict the table prints, ``(row, metric, interval)`` in table order: the family
    that Holm's correction covers."""
    return [(row, m, interval) for row in result.rows for m in _metrics(result)
            if (interval := row.vs_reference.get(m)) is not None]


def holm_line(family: list[tuple[RowResult, str, Interval]], level: float) -> str:
    """The line on many comparisons (`trajbench.evaluation.statistics.survives_holm`)."""
    keep = survives_holm([i for _, _, i in family], level)
    resolved = [(f"{row.label} {metric_label(m)}", k) for (row, m, i), k
                in zip(family, keep, strict=True) if i.verdict in ("better", "worse")]
    alpha = 1 - level
    head = (f"**Many comparisons** (Holm's correction over the table's {len(family)} "
            f"verdicts, family-wise {100 * alpha:g} %; at {100 * alpha:g} % each, about "
            f"{len(family) * alpha:.1f} of {len(family)} verdicts would be resolved by chance "
            f"if no row differed from the reference): ")
    if not resolved:
        return head + "no verdict is resolved, so the correction changes nothing."
    kept = [name for name, k in resolved if k]
    lost = [name for name, k in resolved if not k]
    text = head + f"{len(kept)} of the {len(resolved)} resolved verdicts stay resolved"
    text += f" ({', '.join(kept)})" if kept else ""
    if lost:
        text += f"; resolved on their own but not after the correction: {', '.join(lost)}"
    return text + "."


def _holm_summary(result: TableResult, level: float) -> dict[str, Any]:
    """The JSON's record of `holm_line`: the family's size and each verdict's adjusted
    p-value and whether it stays resolved."""
    family = comparison_family(result)
    adjusted, keep = holm_verdicts([i for _, _, i in family], level)
    per_row: dict[str, dict[str, dict[str, Any]]] = {}
    for (row, m, interval), p, k in zip(family, adjusted, keep, strict=True):
        per_row.setdefault(row.label, {})[m] = {
            "verdict": interval.verdict, "p_value": interval.p_value,
            "holm_p_value": float(p) if math.isfinite(p) else None, "stays_resolved": k}
    return {"method": "Holm step-down over every verdict of the table", "family": len(family),
            "family_level": level, "verdicts": per_row}


def _seeds_needed_text(row: RowResult, metric: str) -> str:
    interval = row.vs_reference[metric]
    return (f"{row.label} on {metric_label(metric)} ({interval.estimate:+.3f}): about "
            f"{interval.seeds_to_resolve} seeds per row")


def _paper_line(result: TableResult) -> str:
    """Per row and metric with a published number: inside the spread of one run of ours
    (`trajbench.evaluation.statistics.published_check`) or not."""
    parts = []
    for row in result.rows:
        for m, published in row.published.items():
            values = row.values.get(m)
            if not values or not row.trained:
                continue
            verdict, low, high = published_check(values, published)
            where = "" if low is None else f" against [{low:.3f}, {high:.3f}]"
            parts.append(f"{row.label} {metric_label(m)} {verdict} ({published:.3f}{where})")
    return ("**Against the published numbers** (the paper's value inside the 95 % prediction "
            "interval of one run, from the seed spread: mean ± t s sqrt(1 + 1/n); same scenes, "
            "so no scene noise): " + ("; ".join(parts) if parts else "no row to check") + ".")


def summary(result: TableResult, resamples: int, seed: int, level: float) -> dict[str, Any]:
    """What the JSON keeps of the statistics besides the per-row intervals."""
    metrics = _metrics(result)
    spread = {m: std for m, (std, _) in _pooled(result, metrics).items()}
    mdd = {m: values for m in metrics if (values := _mdds(result, m))}
    return {
        "reference": result.reference, "resamples": resamples, "rng_seed": seed,
        "level": level, "power": POWER,
        "method": METHOD,
        "many_comparisons": _holm_summary(result, level),
        "pooled_seed_std": spread,
        "mdd": {m: {"median": float(np.median(v)), "min": min(v), "max": max(v)}
                for m, v in mdd.items()},
    }
