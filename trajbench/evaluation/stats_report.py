"""``trajbench stats``: is the gap between evaluated runs larger than the noise?

Each **input** is one row of `trajbench.evaluation.statistics` (``{seed: ScenarioValues}`` per
metric). An input names one run or several (``a,b,c``: the seeds of one row), optionally
labelled (``LABEL=a,b``); each run is one of

* an evaluation folder (``metrics.json``, e.g. ``trajbench eval --out``),
* a training run folder, whose ``eval-<split>/metrics.json`` is read (``split`` picks one
  when there are several),
* a ``metrics.json`` file,
* a prediction store (``.parquet`` file, or a folder with ``predictions.parquet`` and no
  ``metrics.json``), scored against ground truth by the caller's `Scorer` (the CLI's: what
  ``trajbench score`` does).

A run's seed is the one its provenance (``extra["seed"]``, written by ``eval --run``) or its
run folder's ``config.json`` records; when some run of a row records none, or they repeat, the
row's seeds are the positions ``0, 1, ...`` (``seed_source`` says which).

`build_report` loads the inputs, refuses in one line what cannot be compared (fewer than two
inputs, different datasets / splits / protocols / track conventions, different scenarios, a
missing metric), and computes, with one `Bootstrap` shared by every row and metric, each row's
interval (`row_interval`) and every pair's difference, later input minus earlier
(`compare_rows`): a paired bootstrap over the same scenarios. `StatsReport.text` is what the
command prints, `StatsReport.to_dict` what ``--json`` writes. `published_checks` compares each
row with a published entry (``leaderboards/published.toml``, loaded by the caller: this layer
does not import the experiments).
"""

from __future__ import annotations

import json
import math
import textwrap
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tabulate import tabulate

from trajbench.evaluation.results import EvalMetrics, MetricsFileError
from trajbench.evaluation.statistics import (
    LEVEL,
    POWER,
    RESAMPLES,
    Bootstrap,
    Interval,
    ScenarioValues,
    StatisticsError,
    check_same_scenarios,
    compare_rows,
    holm_verdicts,
    published_check,
    row_interval,
    scenario_values,
)

STATS_FORMAT = "trajbench-stats/1"
#: the metrics compared by default, per protocol (those that every input has)
DEFAULT_METRICS: dict[str, tuple[str, ...]] = {
    "av1": ("brier_min_fde_k6", "min_fde_k6", "min_ade_k6", "miss_k6"),
    "av2": ("brier_min_fde_k6", "min_fde_k6", "min_ade_k6", "miss_k6"),
    "av2_multi": ("avg_brier_min_fde_k6", "avg_min_fde_k6", "avg_min_ade_k6", "actor_mr_k6"),
}
#: decimals of every printed number
DIGITS = 3
#: width the printed legend is wrapped to
LEGEND_WIDTH = 100

#: ``(store path, split or None, protocol or None) -> score_split result`` of one store
Scorer = Callable[[Path, str | None, str | None], dict[str, Any]]


class StatsError(ValueError):
    """Inputs that ``trajbench stats`` cannot compare; the message is one line."""


# ------------------------------------------------------------------------------------ inputs


@dataclass(frozen=True)
class InputSpec:
    """One command-line input: its label and the runs (paths) of its row."""

    label: str
    paths: tuple[Path, ...]


def parse_input(text: str) -> InputSpec:
    """``[LABEL=]path[,path...]`` → `InputSpec` (default label: the runs' names, `run_name`)."""
    label, sep, rest = text.partition("=")
    if not sep or not label or "/" in label or "," in label or Path(text).exists():
        label, rest = "", text
    parts = [p for p in rest.split(",") if p]
    if not parts:
        raise StatsError(f"input {text!r} names no path")
    paths = tuple(Path(p) for p in parts)
    return InputSpec(label or ",".join(run_name(p) for p in paths), paths)


def run_name(path: Path) -> str:
    """The name that tells a run apart: the path's name (less ``.parquet`` / ``.json``), or its
    folder's for the generic names an evaluation writes (``metrics.json``,
    ``predictions.parquet``, ``eval-<split>``)."""
    path = Path(path)
    while path.name in ("metrics.json", "predictions.parquet") or path.name.startswith("eval-"):
        if path.parent == path or not path.parent.name:
            break
        path = path.parent
    if path.suffix in (".parquet", ".json"):
        return path.stem
    return path.name or str(path)


@dataclass
class Run:
    """One evaluated run of an input: where its scores come from and what they are.

    ``kind``: ``evaluation`` / ``run`` / ``metrics`` / ``store``; ``source``: the file read
    (``metrics.json`` or the store); ``scores``: protocol → `score_store` result (a store's
    after `Scorer`); ``seed``: the recorded seed (None: not recorded)."""

    path: Path
    kind: str
    source: Path
    provenance: dict[str, Any]
    headline: str | None
    scores: dict[str, dict[str, Any]] = field(default_factory=dict)
    seed: int | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def dataset(self) -> str:
        return str(self.provenance.get("dataset", "?"))

    @property
    def split(self) -> str:
        return str(self.provenance.get("split", "?"))


def _eval_folders(folder: Path) -> list[Path]:
    return sorted(p for p in folder.glob("eval-*") if (p / "metrics.json").is_file())


def _run_folder_metrics(folder: Path, split: str | None) -> Path:
    """A training run folder's ``eval-<split>/metrics.json`` (its only one, or `split`'s)."""
    found = _eval_folders(folder)
    names = ", ".join(p.name for p in found)
    if split is not None:
        wanted = folder / f"eval-{split}" / "metrics.json"
        if not wanted.is_file():
            raise StatsError(f"{folder}: no eval-{split}/metrics.json in this run folder "
                             f"(have {names or 'no evaluation'})")
        return wanted
    if len(found) > 1:
        raise StatsError(f"{folder}: {len(found)} evaluations in this run folder ({names}): "
                         f"pick one with --split")
    return found[0] / "metrics.json"


def _recorded_seed(provenance: Mapping[str, Any], run_dir: Path | None) -> int | None:
    """The seed of a run: its provenance's ``extra["seed"]``, else its run folder's spec."""
    seed = (provenance.get("extra") or {}).get("seed")
    if seed is None and run_dir is not None and (run_dir / "config.json").is_file():
        try:
            seed = json.loads((run_dir / "config.json").read_text())["spec"]["seed"]
        except (OSError, ValueError, KeyError, TypeError):
            seed = None
    try:
        return None if seed is None else int(seed)
    except (TypeError, ValueError):
        return None


def locate_run(path: Path, split: str | None = None) -> Run:
    """The `Run` at `path` (module docstring), its metrics read, a store not yet scored."""
    path = Path(path)
    if not path.exists():
        raise StatsError(f"{path}: no such file or folder")
    run_dir: Path | None = None
    if path.is_dir() and _eval_folders(path):
        kind, source, run_dir = "run", _run_folder_metrics(path, split), path
    elif path.is_dir() and (path / "config.json").is_file():
        raise StatsError(f"{path}: a training run folder without an evaluation: run "
                         f"trajbench eval --run {path} --split val --out {path}/eval-val")
    elif path.is_dir() and (path / "metrics.json").is_file():
        kind, source = "evaluation", path / "metrics.json"
        if path.name.startswith("eval-") and (path.parent / "config.json").is_file():
            run_dir = path.parent
    elif path.is_dir() and (path / "predictions.parquet").is_file():
        kind, source = "store", path / "predictions.parquet"
    elif path.is_dir():
        raise StatsError(f"{path}: not an evaluation folder (no metrics.json), a training run "
                         f"(no eval-<split>/metrics.json) or a prediction store (no "
                         f"predictions.parquet)")
    elif path.suffix == ".parquet":
        kind, source = "store", path
    else:
        kind, source = "metrics", path
        if path.parent.name.startswith("eval-") and (path.parent.parent / "config.json").is_file():
            run_dir = path.parent.parent
    if kind == "store":
        from trajbench.evaluation.store_files import StoreReader

        provenance = StoreReader(source).provenance.to_dict()
        return Run(path, kind, source, provenance, None,
                   seed=_recorded_seed(provenance, None))
    try:
        metrics = EvalMetrics.read(source)
    except MetricsFileError as exc:
        raise StatsError(str(exc)) from None
    notes = []
    if metrics.skipped_scenarios:
        notes.append(f"{len(metrics.skipped_scenarios)} scenario(s) of the split could not be "
                     f"preprocessed and are not scored")
    if metrics.ground_truth_failures:
        notes.append(f"{len(metrics.ground_truth_failures)} scenario(s) without readable ground "
                     f"truth are not scored")
    return Run(path, kind, source, dict(metrics.provenance), metrics.protocol,
               dict(metrics.scores), _recorded_seed(metrics.provenance, run_dir), notes)


@dataclass
class StatsInput:
    """One row: its label, runs and seeds (``seed_source``: ``recorded`` or ``position``)."""

    label: str
    runs: list[Run]
    seeds: list[int]
    seed_source: str

    def run_names(self) -> list[str]:
        """How each run is named in messages: the label, or ``label seed N`` in a row of many."""
        if len(self.runs) == 1:
            return [self.label]
        return [f"{self.label} seed {s}" for s in self.seeds]


def _row_seeds(label: str, runs: Sequence[Run]) -> tuple[list[int], str]:
    recorded = [r.seed for r in runs]
    if len(runs) == 1:
        return [recorded[0] if recorded[0] is not None else 0], (
            "recorded" if recorded[0] is not None else "position")
    if all(s is not None for s in recorded):
        seeds = [int(s) for s in recorded if s is not None]
        if len(set(seeds)) == len(seeds):
            return seeds, "recorded"
        twice = next(s for s in seeds if seeds.count(s) > 1)
        same = [str(r.path) for r in runs if r.seed == twice]
        raise StatsError(f"{label}: {same[0]} and {same[1]} both record seed {twice}: the runs "
                         f"of one input must be different seeds of the same configuration")
    return list(range(len(runs))), "position"


def _check_same_data(inputs: Sequence[StatsInput], split: str | None) -> None:
    """One line naming two inputs whose runs' provenance differs in dataset or split."""
    named = [(name, run) for item in inputs for name, run in zip(item.run_names(), item.runs,
                                                                  strict=True)]
    first_name, first = named[0]
    for name, run in named:
        if split is not None and run.split != split:
            raise StatsError(f"{name} ({run.path}) was evaluated on split {run.split!r}, not "
                             f"--split {split}")
        if (run.dataset, run.split) != (first.dataset, first.split):
            raise StatsError(f"{first_name} is {first.dataset} {first.split} and {name} is "
                             f"{run.dataset} {run.split} (provenance): compare runs of the same "
                             f"dataset and split")


def _check_protocol(inputs: Sequence[StatsInput], protocol: str | None) -> str | None:
    """The protocol every input is compared under (None: only stores, the scorer's default)."""
    if protocol is not None:
        return protocol
    seen: tuple[str, str] | None = None
    for item in inputs:
        for name, run in zip(item.run_names(), item.runs, strict=True):
            if run.headline is None:
                continue
            if seen is None:
                seen = (name, run.headline)
            elif run.headline != seen[1]:
                raise StatsError(f"{seen[0]} has headline protocol {seen[1]} and {name} "
                                 f"{run.headline}: give --protocol to compare them under one")
    return seen[1] if seen else None


def load_inputs(texts: Sequence[str], *, split: str | None = None,
                protocol: str | None = None,
                scorer: Scorer | None = None) -> tuple[list[StatsInput], str]:
    """The inputs of `texts` and the protocol they are compared under, every store scored with
    `scorer` (None: a store is refused, naming what scoring it needs)."""
    if len(texts) < 2:
        raise StatsError(f"stats compares at least 2 inputs, got {len(texts)}"
                         + (f" ({texts[0]})" if texts else ""))
    specs = [parse_input(t) for t in texts]
    labels: dict[str, int] = {}
    inputs: list[StatsInput] = []
    for spec in specs:
        label = spec.label
        labels[label] = labels.get(label, 0) + 1
        if labels[label] > 1:
            label = f"{label} ({labels[label]})"
        runs = [locate_run(p, split) for p in spec.paths]
        seeds, source = _row_seeds(label, runs)
        inputs.append(StatsInput(label, runs, seeds, source))
    _check_same_data(inputs, split)
    chosen = _check_protocol(inputs, protocol)
    for item in inputs:
        for name, run in zip(item.run_names(), item.runs, strict=True):
            if run.kind != "store":
                continue
            if scorer is None:
                raise StatsError(f"{name} ({run.source}) is a prediction store: scoring it "
                                 f"against ground truth needs --dataset and --root")
            result = scorer(run.source, split, chosen)
            chosen = chosen or str(result["protocol"])
            run.scores = {str(result["protocol"]): result}
    assert chosen is not None  # every input is a metrics file or a scored store
    for item in inputs:
        for name, run in zip(item.run_names(), item.runs, strict=True):
            if chosen not in run.scores:
                raise StatsError(f"{name} ({run.source}) has no {chosen} scores (has "
                                 f"{', '.join(sorted(run.scores))})")
    _check_conventions(inputs, chosen)
    return inputs, chosen


def _check_conventions(inputs: Sequence[StatsInput], protocol: str) -> None:
    """Refuse runs scored over different tracks or probability conventions (one line)."""
    seen: tuple[str, tuple[Any, Any]] | None = None
    for item in inputs:
        for name, run in zip(item.run_names(), item.runs, strict=True):
            scores = run.scores[protocol]
            key = ((scores.get("conventions") or {}).get("tracks"),
                   bool(scores.get("renormalized")))
            if seen is None:
                seen = (name, key)
            elif key != seen[1]:
                def words(k: tuple[Any, Any]) -> str:
                    return f"tracks {k[0]}" + (", renormalized" if k[1] else "")
                raise StatsError(f"{seen[0]} was scored with {words(seen[1])} and {name} with "
                                 f"{words(key)}: not the same numbers")


# ---------------------------------------------------------------------------------- report


@dataclass
class PublishedCheck:
    """An input's per-seed values of one metric beside a published number: the prediction
    interval of one run (`trajbench.evaluation.statistics.published_check`; None with one
    seed) and the verdict."""

    label: str
    metric: str
    published: float
    estimate: float
    low: float | None
    high: float | None
    verdict: str
    caveat: str

    def to_dict(self) -> dict[str, Any]:
        return {"input": self.label, "metric": self.metric, "published": self.published,
                "estimate": self.estimate, "low": self.low, "high": self.high,
                "interval": "prediction interval of one run over the seeds", "verdict":
                self.verdict, "caveat": self.caveat}


@dataclass
class StatsReport:
    """Everything ``trajbench stats`` prints and writes (module docstring)."""

    inputs: list[StatsInput]
    protocol: str
    metrics: list[str]
    scenarios: int
    resamples: int
    seed: int
    level: float
    #: label → metric → the row's interval
    intervals: dict[str, dict[str, Interval]]
    #: label → metric → seed → that run's value
    values: dict[str, dict[str, dict[int, float]]]
    #: ``(later label, earlier label, metric → interval of later - earlier)``
    pairs: list[tuple[str, str, dict[str, Interval]]]
    published_key: str | None = None
    published_entry: dict[str, Any] | None = None
    published: list[PublishedCheck] = field(default_factory=list)

    @property
    def dataset(self) -> str:
        return self.inputs[0].runs[0].dataset

    @property
    def split(self) -> str:
        return self.inputs[0].runs[0].split

    def legend(self) -> str:
        """What the intervals mean, in words."""
        pct = f"{100 * self.level:g} %"
        return (f"intervals: {pct}, bootstrap over the same {self.scenarios} scenarios "
                f"({self.resamples:,} resamples, seed {self.seed}; percentile, expanded for "
                f"few scenarios); a difference (later input minus earlier) is paired scenario by "
                f"scenario, and seed by seed between inputs with the same seeds; inputs with 2+ "
                f"seeds add a t-distributed seed level, a one-seed input covers scenario noise "
                f"only (another training seed can move it further). Lower is better: 'better' / "
                f"'worse' when the whole interval of the difference is below / above 0, 'not "
                f"resolved' when it holds 0 (the data cannot tell the two apart). mdd: the "
                f"smallest true difference that such an interval resolves in "
                f"{100 * POWER:g} % of repeated experiments. after Holm: whether a resolved "
                f"verdict stays resolved when the family-wise error over all the differences "
                f"listed is held at {100 * (1 - self.level):g} % (Holm's step-down correction "
                f"of their bootstrap p-values).")

    def text(self) -> str:
        """The printed report: inputs, pairs, published checks, legend."""
        head = (f"{len(self.inputs)} inputs, {self.dataset} {self.split}, protocol "
                f"{self.protocol}, {self.scenarios} scenarios")
        rows = []
        for item in self.inputs:
            ints = self.intervals[item.label]
            sources = {i.sources for i in ints.values()}
            covers = ("scenario noise only (one seed)" if len(item.runs) == 1
                      else " / ".join(sorted(sources)))
            rows.append([item.label, _seed_text(item), str(self.scenarios),
                         *[ints[m].describe(DIGITS) for m in self.metrics], covers])
        lines = [head, "", tabulate(rows, headers=["input", "seeds", "scenarios", *self.metrics,
                                                   "interval covers"],
                                    tablefmt="github", disable_numparse=True)]
        notes = [f"note: {name}: {note}" for item in self.inputs
                 for name, run in zip(item.run_names(), item.runs, strict=True)
                 for note in run.notes]
        lines += notes
        pair_rows = []
        holm_p, kept = self.holm()
        for k, (later, earlier, by_metric) in enumerate(self.pairs):
            for m in self.metrics:
                iv = by_metric[m]
                after = ("" if iv.verdict not in ("better", "worse")
                         else iv.verdict if kept[k, m] else "not resolved")
                pair_rows.append([f"{later} vs {earlier}", m, iv.describe(DIGITS),
                                  _number(iv.mdd), after, _resolve_text(iv)])
        headers = ["pair (later - earlier)", "metric", "difference [interval] verdict", "mdd",
                   f"after Holm ({len(pair_rows)} tests)", "note"]
        if not any(r[-1] for r in pair_rows):  # no unresolved gap with a seed level
            headers, pair_rows = headers[:-1], [r[:-1] for r in pair_rows]
        if len(pair_rows) < 2:  # one test: the correction changes nothing
            headers, pair_rows = headers[:4] + headers[5:], [r[:4] + r[5:] for r in pair_rows]
        lines += ["", tabulate(pair_rows, headers=headers, tablefmt="github",
                               disable_numparse=True)]
        if self.published_key is not None:
            lines += ["", *self.published_lines()]
        lines += ["", textwrap.fill(self.legend(), LEGEND_WIDTH, break_on_hyphens=False)]
        return "\n".join(lines)

    def holm(self) -> tuple[dict[tuple[int, str], float], dict[tuple[int, str], bool]]:
        """Per ``(pair index, metric)``: the Holm adjusted p-value over every pair and metric
        of the report, and whether a resolved verdict stays resolved at the family-wise
        ``1 - level`` (`trajbench.evaluation.statistics.holm_verdicts`)."""
        keys = [(k, m) for k in range(len(self.pairs)) for m in self.metrics]
        adjusted, keep = holm_verdicts([self.pairs[k][2][m] for k, m in keys], self.level)
        return ({key: float(a) for key, a in zip(keys, adjusted, strict=True)},
                dict(zip(keys, keep, strict=True)))

    def published_lines(self) -> list[str]:
        entry = self.published_entry or {}
        head = (f"published {self.published_key}: {entry.get('source', '?')} "
                f"({entry.get('dataset', '?')} {entry.get('split', '?')})")
        if not self.published:
            return [head, f"  no published value for {', '.join(self.metrics)} in this entry"]
        return [head] + [
            f"  {c.label} {c.metric}: paper {c.published:.{DIGITS}f}, ours "
            f"{c.estimate:.{DIGITS}f}"
            + ("" if c.low is None or c.high is None
               else f" (one run: [{c.low:.{DIGITS}f}, {c.high:.{DIGITS}f}])")
            + f": {c.verdict} ({c.caveat})" for c in self.published]

    def to_dict(self) -> dict[str, Any]:
        """The ``--json`` document (strict JSON through `dumps_strict`)."""
        inputs = []
        for item in self.inputs:
            inputs.append({
                "label": item.label, "seeds": item.seeds, "seed_source": item.seed_source,
                "runs": [{"path": str(r.path), "kind": r.kind, "source": str(r.source),
                          "seed": s, "provenance": r.provenance, "notes": r.notes}
                         for r, s in zip(item.runs, item.seeds, strict=True)],
                "metrics": {m: {"interval": self.intervals[item.label][m].to_dict(),
                                "per_seed": {str(s): v for s, v in
                                             self.values[item.label][m].items()}}
                            for m in self.metrics}})
        holm_p, kept = self.holm()
        return {
            "format": STATS_FORMAT, "dataset": self.dataset, "split": self.split,
            "protocol": self.protocol, "metrics": self.metrics, "scenarios": self.scenarios,
            "resamples": self.resamples, "seed": self.seed, "level": self.level,
            "inputs": inputs,
            "pairs": [{"row": later, "reference": earlier, "difference": "row - reference",
                       "metrics": {m: {**iv.to_dict(),
                                       "holm_p_value": _finite_or_none(holm_p[k, m]),
                                       "stays_resolved_after_holm": kept[k, m]}
                                   for m, iv in by_metric.items()}}
                      for k, (later, earlier, by_metric) in enumerate(self.pairs)],
            "holm": {"method": "Holm step-down over every pair and metric of the report",
                     "tests": len(holm_p), "family_level": self.level},
            "published": None if self.published_key is None else {
                "key": self.published_key, "entry": self.published_entry,
                "checks": [c.to_dict() for c in self.published]},
            "legend": self.legend()}


def _seed_text(item: StatsInput) -> str:
    """``2: 0,1`` (recorded seeds), ``1`` / ``2 (not recorded)`` (seeds by position)."""
    n = len(item.seeds)
    if item.seed_source == "recorded":
        return f"{n}: {','.join(str(s) for s in item.seeds)}"
    return str(n) if n == 1 else f"{n} (not recorded)"


def _finite_or_none(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _number(value: float | None) -> str:
    return "" if value is None or not math.isfinite(value) else f"{value:.{DIGITS}f}"


def _resolve_text(iv: Interval) -> str:
    if iv.verdict != "not resolved" or iv.sources == "scenarios":
        return ""
    if iv.seeds_to_resolve is not None:
        return f"~{iv.seeds_to_resolve} seeds per input would resolve it (estimate)"
    return iv.resolve_note or ""


def choose_metrics(inputs: Sequence[StatsInput], protocol: str,
                   metrics: Sequence[str] | None) -> list[str]:
    """`metrics`, or the protocol's `DEFAULT_METRICS` that every run has; refuses a named
    metric that a run lacks, naming it."""
    runs = [(name, run) for item in inputs
            for name, run in zip(item.run_names(), item.runs, strict=True)]
    def has(run: Run, metric: str) -> bool:
        scores = run.scores[protocol]
        return metric in (scores.get("metrics") or {}) or metric in (
            scores.get("per_scenario") or {})
    if metrics:
        for m in metrics:
            for name, run in runs:
                if not has(run, m):
                    known = ", ".join(k for k in run.scores[protocol].get("metrics", {})
                                      if k != "n")
                    raise StatsError(f"{name} ({run.source}) has no {protocol} metric {m!r} "
                                     f"(has {known})")
        return list(dict.fromkeys(metrics))
    chosen = [m for m in DEFAULT_METRICS.get(protocol, ()) if all(has(r, m) for _, r in runs)]
    if not chosen:
        raise StatsError(f"the inputs share none of the default {protocol} metrics "
                         f"({', '.join(DEFAULT_METRICS.get(protocol, ()))}): give --metrics")
    return chosen


def _samples(inputs: Sequence[StatsInput], protocol: str,
             metric: str) -> dict[str, dict[int, ScenarioValues]]:
    """label → seed → run sample of `metric`, every run on the same scenarios."""
    rows: dict[str, dict[int, ScenarioValues]] = {}
    named: dict[str, ScenarioValues] = {}
    for item in inputs:
        row: dict[int, ScenarioValues] = {}
        for name, run, seed in zip(item.run_names(), item.runs, item.seeds, strict=True):
            try:
                sample = scenario_values(run.scores[protocol], metric, name)
            except StatisticsError as exc:
                raise StatsError(str(exc)) from None
            row[seed] = named[name] = sample
        rows[item.label] = row
    try:
        check_same_scenarios(named)
    except StatisticsError as exc:
        raise StatsError(str(exc)) from None
    return rows


def published_checks(inputs: Sequence[StatsInput],
                     values: Mapping[str, Mapping[str, Mapping[int, float]]],
                     metrics: Sequence[str], entry: Mapping[str, Any]) -> list[PublishedCheck]:
    """Per input and metric with a published value in `entry` (the exact name, else without
    the ``_k6`` suffix, as the AV2 multi-world entry names them): whether the number lies in
    the spread of one run of the input (`published_check`: its per-seed `values`, 2+ seeds).
    Synthetic data, or another dataset or split than the paper's, get no verdict."""
    paper = f"{str(entry.get('dataset', '?')).upper()} {entry.get('split', '?')}"
    out = []
    for item in inputs:
        run = item.runs[0]
        data = f"{run.dataset} {run.split}"
        for m in metrics:
            key = m if m in entry else m.removesuffix("_k6")
            value = entry.get(key)
            if isinstance(value, bool) or not isinstance(value, int | float):
                continue
            seeds = list(values[item.label][m].values())
            estimate = sum(seeds) / len(seeds)
            low: float | None = None
            high: float | None = None
            if run.dataset == "synthetic" or run.dataset != entry.get("dataset") or \
                    run.split != entry.get("split"):
                why = ("synthetic data" if run.dataset == "synthetic"
                       else f"the paper measured {paper}, this input is {data}")
                verdict, caveat = "the paper's numbers are not comparable", why
            else:
                verdict, low, high = published_check(seeds, float(value))
                caveat = (f"only meaningful under the paper's protocol (full recipe) on "
                          f"{paper}; this input: {len(seeds)} seed(s), {data}")
            out.append(PublishedCheck(item.label, m, float(value), estimate, low, high, verdict,
                                      caveat))
    return out


def _pairable(a: StatsInput, b: StatsInput) -> bool:
    """Seeds are paired only where both inputs record them (positions are not seeds)."""
    return a.seed_source == "recorded" and b.seed_source == "recorded"


def build_report(texts: Sequence[str], *, metrics: Sequence[str] | None = None,
                 protocol: str | None = None, split: str | None = None,
                 scorer: Scorer | None = None, resamples: int = RESAMPLES, seed: int = 0,
                 level: float = LEVEL, published: tuple[str, Mapping[str, Any]] | None = None,
                 ) -> StatsReport:
    """Load `texts` (`load_inputs`), then every row's interval and every pair's difference per
    metric under one shared `Bootstrap`; `published`: ``(key, entry)`` of a published entry to
    check the rows against (`published_checks`)."""
    inputs, chosen = load_inputs(texts, split=split, protocol=protocol, scorer=scorer)
    names = choose_metrics(inputs, chosen, metrics)
    samples = {m: _samples(inputs, chosen, m) for m in names}
    first = next(iter(next(iter(samples[names[0]].values())).values()))
    try:
        boot = Bootstrap(first.num_scenarios, resamples, seed, level)
    except StatisticsError as exc:
        raise StatsError(str(exc)) from None
    boot.precompute([[row[s] for s in sorted(row)] for m in names
                     for row in samples[m].values()])
    intervals = {item.label: {m: row_interval(samples[m][item.label], boot) for m in names}
                 for item in inputs}
    values = {item.label: {m: {s: x.value for s, x in samples[m][item.label].items()}
                           for m in names} for item in inputs}
    pairs = []
    for j, later in enumerate(inputs):
        for earlier in inputs[:j]:
            pairs.append((later.label, earlier.label,
                          {m: compare_rows(samples[m][later.label], samples[m][earlier.label],
                                           boot, pair_seeds=_pairable(later, earlier))
                           for m in names}))
    report = StatsReport(inputs, chosen, names, first.num_scenarios, resamples, seed, level,
                         intervals, values, pairs)
    if published is not None:
        report.published_key, entry = published[0], dict(published[1])
        report.published_entry = entry
        report.published = published_checks(inputs, values, names, entry)
    return report


__all__ = ["DEFAULT_METRICS", "STATS_FORMAT", "InputSpec", "PublishedCheck", "Run", "Scorer",
           "StatsError", "StatsInput", "StatsReport", "build_report", "choose_metrics",
           "load_inputs", "locate_run", "parse_input", "published_checks", "run_name"]
