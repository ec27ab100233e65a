"""Statistics of results: seed intervals, paired scenario bootstraps, verdicts.

Every table kind, ``trajbench compare``, the ensemble study and ``trajbench stats`` use this one
module. Its inputs are **run samples** (`ScenarioValues`): one evaluated run's contribution to
one metric, scenario by scenario, as ``(sums [S], counts [S])`` such that the metric is
``sum(sums) / sum(counts)``. That is how each official metric is computed, so resampling
scenarios and recomputing the ratio bootstraps every metric the way it is computed:

* a mean over scenarios (AV1 and AV2 focal-track metrics, av2_multi world metrics): the
  scenario's value, count 1 (count 0 where the metric core leaves a NaN out of its mean);
* a mean over scored tracks (AV2 ``--tracks scored``): the scenario's track sum and track count;
* a miss rate (``miss_k6``) is a mean of 0/1 indicators like any other mean; the pooled actor
  miss rate of av2_multi (``actor_mr_pooled_k*``) is misses over scored actors: the scenario's
  misses and its scored actors.

`scenario_values` builds a run sample from a ``score_store`` result and refuses one whose
per-scenario values do not reproduce the overall number (1e-9 relative): a bootstrap of the
wrong values would be a plausible interval of the wrong number.

**Rows and seeds.** A row is ``{seed: ScenarioValues}`` over the same scenarios (one val split).
Its value is the mean over seeds. The interval of a row, or of the difference of two rows, has
two levels:

* **scenarios**: one set of bootstrap weights per resample (10,000 by default, seeded) is shared
  by every seed and every row, because every run is scored on the same scenes: the difference of
  two rows is therefore a **paired** bootstrap over scenarios. The interval is the percentile
  interval of the resamples, with Hesterberg's small-sample expansion (deviations scaled by
  ``sqrt(S / (S - 1)) * t(S - 1) / z``; 1.007 at 256 scenes, 2.69 at 3): percentile rather than
  BCa because the statistics are ratios of sums over hundreds of scenes, whose resampling
  distributions are close to symmetric (BCa's acceleration is of order skewness / sqrt(S)), and
  because BCa has no counterpart for the seed level below; the expansion corrects the percentile
  interval's known narrowness on the 3-13-scene subsets of the hard-samples table. The
  simulation tests (tests/evaluation/test_statistics_simulation.py) measure the coverage, at
  200 scenes and at 3 and 13.
* **seeds** (rows with 2+ seeds): resampling 2-5 seeds with replacement understates their spread
  (the bootstrap variance is (n - 1) / n of the sample variance, and its percentiles have normal
  width where a t with n - 1 degrees of freedom is 2.2x wider at n = 3), so the seed level adds
  ``s * T / sqrt(n)`` to each resample, ``s`` the sample std (ddof 1) over seeds and ``T`` a
  Student-t draw with n - 1 degrees of freedom: the t-interval when seed noise dominates, the
  scenario bootstrap when scenario noise does. Rows with the **same seeds** are paired seed by
  seed (``s`` is the std of the per-seed differences); otherwise the two rows' terms make one
  t draw with ``se^2 = s_a^2 / n_a + s_b^2 / n_b`` and Welch-Satterthwaite degrees of freedom.
  A one-seed learned row against a several-seed row borrows the other row's seed spread
  (``s^2 (1 + 1/n)``, n - 1 df; `Interval.sources` says so); a parameter-free row, which has no
  seed noise, does not (``borrow_seed_spread=False``). Seeds are paired only where they are
  real seed numbers (``pair_seeds``). Fewer than 2 scenes: not computable.
  ``s^2`` already holds the seed-by-scene interaction (the scenario noise that one seed has and
  the others do not share), so the scenario level keeps only the part the seeds share (its
  resampling variance less the interaction, estimated from the covariances between seeds'
  resamples) instead of counting the interaction twice. A one-seed row has no seed level: its
  interval covers scenario noise only, and says so (`Interval.sources`).

**Published numbers**: `published_check` asks whether a published run lies within the spread
of one run of ours (the prediction interval over seeds; same scenes, so no scene noise).

**Verdicts** (lower is better for every metric we report): ``better`` when the whole interval of
``row - reference`` is below 0, ``worse`` when above, ``not resolved`` otherwise, ``not
computable`` with non-finite values. The **minimum detectable difference** is the true gap that
such an interval would resolve in 80 % of repeated experiments at the same seeds and scenes
(half-width plus the 80 % quantile of the resampled deviation: 2.8 standard errors for a normal
spread). For an unresolved gap with a seed level, `Interval.seeds_to_resolve` estimates the
seeds per row at which the interval's half-width falls below the measured gap, if the spread and
the gap stay as measured (an estimate; None when scenario noise alone is wider than the gap).

**Many comparisons.** Each verdict is a test at 5 %: a table of 24 row-metric comparisons in
which no row differs from the reference resolves about one by chance. `Interval.p_value` is
the two-sided bootstrap p-value of "no difference" from the same resamples as the interval
(twice the smaller share of resamples on either side of 0, ``(k + 1) / (B + 1)`` so that it is
never 0): the smallest ``1 - level`` at which the interval reaches 0, so ``p < 0.05`` and a
resolved 95 % interval are the same test, up to the resamples' granularity. `holm` adjusts a
family of such p-values (Holm's step-down method: valid under any dependence, such as the
shared reference row and the shared resamples of one table), and `holm_verdicts` says which
resolved verdicts stay resolved at a family-wise `1 - level`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy import stats as scipy_stats

#: resamples of every bootstrap unless told otherwise
RESAMPLES = 10_000
#: confidence level of every interval unless told otherwise
LEVEL = 0.95
#: power at which the minimum detectable difference is stated
POWER = 0.8
#: largest bootstrap weight block (resamples x scenarios entries) held at once
BLOCK_ENTRIES = 1 << 22
#: relative tolerance within which per-scenario values must reproduce the overall number
REPRODUCE_TOLERANCE = 1e-9
#: the most seeds per row `seeds_to_resolve` looks at
MAX_SEEDS = 1000

#: the method in one line (results files' JSON, `Interval.to_dict`)
METHOD = ("bootstrap over the scenes, the same resamples for every row and seed (a difference is "
          "paired scene by scene); percentile interval with Hesterberg's small-sample expansion; "
          "rows with 2+ seeds add a t-distributed seed level (paired seed by seed for the same "
          "seeds, Welch-Satterthwaite otherwise); trajbench.evaluation.statistics")


class StatisticsError(ValueError):
    """Inputs that cannot be compared (different scenarios, missing values): one line."""


@dataclass(frozen=True)
class ScenarioValues:
    """One run's per-scenario contribution to one metric (module docstring).

    ``scenario_ids [S]`` str, sorted ascending; ``sums [S]`` and ``counts [S]`` float64; the
    metric is ``sums.sum() / counts.sum()`` (`value`)."""

    scenario_ids: np.ndarray
    sums: np.ndarray
    counts: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.scenario_ids)
        if self.sums.shape != (n,) or self.counts.shape != (n,):
            raise StatisticsError(f"per-scenario sums {self.sums.shape} / counts "
                                  f"{self.counts.shape} do not match {n} scenarios")

    @classmethod
    def of_means(cls, scenario_ids: Sequence[str] | np.ndarray,
                 values: Sequence[float] | np.ndarray) -> ScenarioValues:
        """A mean over scenarios: each scenario's value with count 1 (NaN / -inf: left out,
        as the metric core does; +inf stays and makes the metric +inf)."""
        ids = np.asarray(scenario_ids).astype(str)
        vals = np.asarray(values, dtype=np.float64)
        kept = ~(np.isnan(vals) | np.isneginf(vals))
        return cls._sorted(ids, np.where(kept, vals, 0.0), kept.astype(np.float64))

    @classmethod
    def _sorted(cls, ids: np.ndarray, sums: np.ndarray, counts: np.ndarray) -> ScenarioValues:
        order = np.argsort(ids, kind="stable")
        ids = ids[order]
        if len(ids) > 1 and np.any(ids[1:] == ids[:-1]):
            raise StatisticsError(f"scenario {ids[1:][ids[1:] == ids[:-1]][0]} appears twice")
        return cls(ids, np.asarray(sums, np.float64)[order], np.asarray(counts, np.float64)[order])

    @property
    def value(self) -> float:
        total = float(self.counts.sum())
        return float(self.sums.sum()) / total if total > 0 else float("nan")

    @property
    def num_scenarios(self) -> int:
        return len(self.scenario_ids)

    def take(self, indices: np.ndarray) -> ScenarioValues:
        """The sample restricted to the scenarios at `indices` (re-sorted)."""
        idx = np.asarray(indices, dtype=np.int64)
        return ScenarioValues._sorted(self.scenario_ids[idx], self.sums[idx], self.counts[idx])


def scenario_values(scores: Mapping[str, Any], metric: str,
                    source: str = "scores") -> ScenarioValues:
    """The run sample of `metric` from one protocol's ``score_store`` result (module
    docstring); refuses per-scenario values that do not reproduce ``scores["metrics"][metric]``.
    """
    per = scores.get("per_scenario") or {}
    ids = per.get("scenario_ids")
    if ids is None:
        raise StatisticsError(f"{source}: no per-scenario values to resample")
    ids_arr = np.asarray(ids).astype(str)
    headless = int((scores.get("missing") or {}).get("scenarios_without_focal") or 0)
    if headless:
        raise StatisticsError(
            f"{source}: {headless} scored scenario(s) have no prediction for their focal track "
            f"(scored with --allow-missing): per-scenario values are kept by focal track, so "
            f"those scenes' other tracks cannot be resampled; predict the focal tracks")
    if metric.startswith("actor_mr_pooled_k"):
        rate = per.get("actor_mr_" + metric[len("actor_mr_pooled_"):])
        actors = per.get("num_scored")
        if rate is None or actors is None:
            raise StatisticsError(f"{source}: no per-scenario actor miss rates for {metric}")
        n = np.asarray(actors, np.float64)
        sample = ScenarioValues._sorted(ids_arr, np.nan_to_num(np.asarray(rate, np.float64)) * n,
                                        n)
    elif f"track_sum_{metric}" in per:  # a mean over every scored track of each scenario
        sums = np.asarray(per[f"track_sum_{metric}"], np.float64)
        counts = np.asarray(per.get(f"track_n_{metric}", per["num_tracks"]), np.float64)
        sample = ScenarioValues._sorted(ids_arr, sums, counts)
    elif metric in per:
        sample = ScenarioValues.of_means(ids_arr, per[metric])
    else:
        known = ", ".join(k for k in per if k != "scenario_ids")
        raise StatisticsError(f"{source}: no per-scenario {metric!r} (have {known})")
    overall = (scores.get("metrics") or {}).get(metric)
    if overall is not None and not _same(sample.value, float(overall)):
        raise StatisticsError(
            f"{source}: the per-scenario values of {metric} give {sample.value!r}, the overall "
            f"number is {float(overall)!r}: they are not the values that were scored")
    return sample


def has_scenario_values(scores: Mapping[str, Any], metric: str) -> bool:
    """Whether `scores` holds per-scenario values of `metric` (`scenario_values` can build its
    run sample; a metric such as a parameter count has none)."""
    per = scores.get("per_scenario") or {}
    if "scenario_ids" not in per:
        return False
    if metric.startswith("actor_mr_pooled_k"):
        return "actor_mr_" + metric[len("actor_mr_pooled_"):] in per and "num_scored" in per
    if f"track_sum_{metric}" in per:
        return True
    if scores.get("protocol") in ("av1", "av2") and scores.get("num_tracks") is not None and \
            int(scores["num_tracks"]) != len(per["scenario_ids"]):
        return False  # a mean over more tracks than the focal ones, scored before track sums
    return metric in per


def _same(a: float, b: float) -> bool:
    if math.isinf(a) or math.isinf(b) or math.isnan(a) or math.isnan(b):
        return a == b or (math.isnan(a) and math.isnan(b))
    return abs(a - b) <= REPRODUCE_TOLERANCE * max(1.0, abs(b))


def check_same_scenarios(samples: Mapping[str, ScenarioValues]) -> np.ndarray:
    """The common scenario ids ``[S]`` of named samples; one line naming the first two that
    differ (how many scenarios each has, one that only one of them has) otherwise."""
    items = list(samples.items())
    if not items:
        raise StatisticsError("nothing to compare")
    first_name, first = items[0]
    for name, sample in items[1:]:
        if sample.num_scenarios == first.num_scenarios and np.array_equal(
                sample.scenario_ids, first.scenario_ids):
            continue
        only = np.setdiff1d(first.scenario_ids, sample.scenario_ids)
        other = np.setdiff1d(sample.scenario_ids, first.scenario_ids)
        example = (f"{only[0]} only in {first_name}" if len(only)
                   else f"{other[0]} only in {name}")
        raise StatisticsError(
            f"{first_name} covers {first.num_scenarios} scenarios and {name} "
            f"{sample.num_scenarios} ({example}): they are not scored on the same scenarios")
    return first.scenario_ids


# --------------------------------------------------------------------------- seed summaries


@dataclass(frozen=True)
class SeedSummary:
    """A row's per-seed values: n, mean, sample std (ddof 1) and the t-interval of the mean
    (std and interval None for one seed)."""

    n: int
    mean: float
    std: float | None
    low: float | None
    high: float | None
    level: float = LEVEL

    def to_dict(self) -> dict[str, Any]:
        return {"n": self.n, "mean": self.mean, "std": self.std, "low": self.low,
                "high": self.high, "level": self.level, "std_ddof": 1,
                "interval": "t over seeds"}


def seed_summary(values: Sequence[float], level: float = LEVEL) -> SeedSummary:
    """n, mean, sample std and the `level` t-interval of the mean of `values` (one per seed)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise StatisticsError("no values to summarise")
    mean = float(x.mean())
    if x.size == 1:
        return SeedSummary(1, mean, None, None, None, level)
    std = float(x.std(ddof=1))
    half = float(scipy_stats.t.ppf(0.5 + level / 2, x.size - 1)) * std / math.sqrt(x.size)
    return SeedSummary(int(x.size), mean, std, mean - half, mean + half, level)


def published_check(values: Sequence[float], published: float,
                    level: float = LEVEL) -> tuple[str, float | None, float | None]:
    """Whether a published number, one run of the same protocol on the same scenes, is within
    the spread of one run of ours: ``(verdict, low, high)`` of the `level` prediction interval
    over our per-seed `values`, ``mean ± t_{n-1} s sqrt(1 + 1/n)`` (the scenes are the same, so
    scene noise does not enter; the seed spread does, twice: ours and the paper's run).
    ``verdict``: ``consistent with the paper`` / ``differs from the paper``, or ``not
    checkable with one seed`` (no spread measured: low and high None)."""
    x = np.asarray(values, dtype=np.float64)
    if x.size < 2 or not np.all(np.isfinite(x)):
        return "not checkable with one seed" if x.size < 2 else "not computable", None, None
    half = (float(scipy_stats.t.ppf(0.5 + level / 2, x.size - 1)) * float(x.std(ddof=1))
            * math.sqrt(1 + 1 / x.size))
    low, high = float(x.mean()) - half, float(x.mean()) + half
    inside = low <= published <= high
    return ("consistent with the paper" if inside else "differs from the paper"), low, high


# ------------------------------------------------------------------------------ bootstrap


def expansion(num_scenarios: int, level: float = LEVEL) -> float:
    """Hesterberg's small-sample factor for percentile deviations over `num_scenarios`:
    ``sqrt(S / (S - 1)) * t_{S-1} / z`` at the `level` quantile (1 for S < 2)."""
    if num_scenarios < 2:
        return 1.0
    q = 0.5 + level / 2
    return (math.sqrt(num_scenarios / (num_scenarios - 1))
            * float(scipy_stats.t.ppf(q, num_scenarios - 1)) / float(scipy_stats.norm.ppf(q)))


@dataclass(frozen=True)
class Bootstrap:
    """The resampling plan of one set of `num_scenarios` scenes: `resamples` draws of scenario
    weights from `seed` (the same draws for every row and seed scored on those scenes), and the
    Student-t draws of the seed level from a second stream of the same seed."""

    num_scenarios: int
    resamples: int = RESAMPLES
    seed: int = 0
    level: float = LEVEL

    def __post_init__(self) -> None:
        if self.num_scenarios < 1:
            raise StatisticsError("no scenarios to resample")
        if self.resamples < 100:
            raise StatisticsError(f"resamples must be at least 100, got {self.resamples}")
        if not 0.5 < self.level < 1:
            raise StatisticsError(f"level must be in (0.5, 1), got {self.level}")

    # `precompute` keeps its results in the instance's __dict__, not in a field: a field would
    # be copied by dataclasses.replace, and a Bootstrap with another seed would read them

    def weight_blocks(self) -> Iterator[np.ndarray]:
        """``[b, S]`` float64 multinomial scenario weights (each row sums to S), block by block;
        the same sequence on every call."""
        s = self.num_scenarios
        rng = np.random.default_rng([self.seed, 0])
        block = max(1, BLOCK_ENTRIES // s)
        for start in range(0, self.resamples, block):
            b = min(block, self.resamples - start)
            picks = rng.integers(0, s, size=(b, s)) + (np.arange(b) * s)[:, None]
            yield np.bincount(picks.ravel(), minlength=b * s).reshape(b, s).astype(np.float64)

    def precompute(self, samples: Sequence[Sequence[ScenarioValues]]) -> None:
        """Resample these groups now, in one pass over the weights, and keep the results:
        later `statistics` calls for them (the same sample objects) read them instead of
        drawing the weights again (seconds per pass on a 40k-scene split)."""
        done = self.statistics(samples)
        cache = self.__dict__.setdefault("_resampled", {})
        for group, values in zip(samples, done, strict=True):
            cache[tuple(id(x) for x in group)] = (tuple(group), values)

    def _cached(self, group: Sequence[ScenarioValues]) -> np.ndarray | None:
        hit = self.__dict__.get("_resampled", {}).get(tuple(id(x) for x in group))
        if hit is None or any(a is not b for a, b in zip(hit[0], group, strict=True)):
            return None  # the cache holds its samples, so an id is never reused while cached
        return hit[1]

    def statistics(self, samples: Sequence[Sequence[ScenarioValues]]) -> list[np.ndarray]:
        """Per group of samples (a row's seeds), ``[B, n]`` resampled values of each sample
        (ratio of weighted sums), all under the same weights, in one pass (groups given to
        `precompute` are read back)."""
        cached = [self._cached(group) for group in samples]
        if all(c is not None for c in cached):
            return [c for c in cached if c is not None]
        sums = [np.stack([x.sums for x in group], axis=1) for group in samples]
        counts = [np.stack([x.counts for x in group], axis=1) for group in samples]
        with np.errstate(invalid="ignore", divide="ignore"):
            out: list[list[np.ndarray]] = [[] for _ in samples]
            for w in self.weight_blocks():
                for i in range(len(samples)):
                    num = _weighted(w, sums[i])
                    out[i].append(num / (w @ counts[i]))
        return [np.concatenate(parts) for parts in out]

    def t_draws(self, stream: int, df: float) -> np.ndarray:
        """``[B]`` Student-t draws with `df` (> 0, may be fractional) degrees of freedom from
        stream `stream` (>= 1)."""
        rng = np.random.default_rng([self.seed, stream])
        return rng.standard_t(df, size=self.resamples)


def _weighted(weights: np.ndarray, sums: np.ndarray) -> np.ndarray:
    """``weights [b, S] @ sums [S, n]`` where +inf sums stay +inf (a matmul would make
    0 * inf = NaN for a scene a resample leaves out, and count it where it is drawn)."""
    inf = np.isposinf(sums)
    if not inf.any():
        return weights @ sums
    finite = weights @ np.where(inf, 0.0, sums)
    hit = (weights > 0).astype(np.float64) @ inf.astype(np.float64)
    return np.where(hit > 0, np.inf, finite)


# ------------------------------------------------------------------------------ intervals


@dataclass(frozen=True)
class Interval:
    """The estimate and `level` interval of a row's value or of ``row - reference``.

    ``sources``: ``"scenarios"`` (one seed, or a comparison conditional on the seeds),
    ``"seeds and scenarios"``, or, for a one-seed row against a several-seed one, ``"scenarios
    and the <side>'s seeds (...)"``; ``paired``: whether the two rows were paired seed by seed
    (None for a single row). `mdd`: the minimum detectable difference; `seeds_to_resolve` (module
    docstring)."""

    estimate: float
    low: float
    high: float
    level: float
    sources: str
    seeds: tuple[int, ...]
    scenarios: int
    resamples: int
    rng_seed: int
    paired: bool | None = None
    mdd: float | None = None
    seeds_to_resolve: int | None = None
    #: what the estimate of `seeds_to_resolve` could not give, in words (None: nothing)
    resolve_note: str | None = None
    #: False for the interval of one row's value (no verdict: nothing to compare with)
    comparison: bool = True
    #: two-sided bootstrap p-value of "no difference" (module docstring; None: a row's own
    #: interval; NaN: not computable)
    p_value: float | None = None

    @property
    def finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.estimate, self.low, self.high))

    @property
    def verdict(self) -> str:
        """``better`` / ``worse`` / ``not resolved`` / ``not computable`` (lower is better);
        ``""`` for a row's own interval."""
        if not self.comparison:
            return ""
        if not self.finite:
            return "not computable"
        if self.high < 0:
            return "better"
        if self.low > 0:
            return "worse"
        return "not resolved"

    @property
    def half_width(self) -> float:
        return (self.high - self.low) / 2

    def to_dict(self) -> dict[str, Any]:
        return {"comparison": self.comparison, "estimate": self.estimate, "low": self.low,
                "high": self.high, "level": self.level, "verdict": self.verdict,
                "sources": self.sources,
                "paired": self.paired, "seeds": list(self.seeds), "scenarios": self.scenarios,
                "resamples": self.resamples, "rng_seed": self.rng_seed,
                "method": METHOD,
                "mdd": self.mdd, "mdd_power": POWER, "seeds_to_resolve": self.seeds_to_resolve,
                "resolve_note": self.resolve_note, "p_value": self.p_value}

    def describe(self, digits: int = 3) -> str:
        """``+0.123 [+0.050, +0.196] worse`` (a row's own interval: ``2.117 [1.950, 2.284]``)."""
        sign = "+" if self.comparison else ""
        if not self.finite:
            return f"{self.estimate:{sign}.{digits}f} (not computable)"
        text = (f"{self.estimate:{sign}.{digits}f} [{self.low:{sign}.{digits}f}, "
                f"{self.high:{sign}.{digits}f}]")
        return f"{text} {self.verdict}" if self.comparison else text


def _row_matrix(row: Mapping[int, ScenarioValues]) -> tuple[list[int], list[ScenarioValues]]:
    seeds = sorted(row)
    if not seeds:
        raise StatisticsError("a row without finished seeds")
    return seeds, [row[s] for s in seeds]


def _point(samples: Sequence[ScenarioValues]) -> np.ndarray:
    return np.array([x.value for x in samples], dtype=np.float64)


def _quantiles(values: np.ndarray, level: float) -> tuple[float, float, float]:
    """``(low, high, mdd)`` of resampled ``estimate + deviation`` values (module docstring)."""
    if not np.all(np.isfinite(values)):
        return float("nan"), float("nan"), float("nan")
    lo, hi = np.quantile(values, [0.5 - level / 2, 0.5 + level / 2])
    p_lo, p_hi = np.quantile(values, [1 - POWER, POWER])
    return float(lo), float(hi), float((hi - lo) / 2 + (p_hi - p_lo) / 2)


def row_interval(row: Mapping[int, ScenarioValues], bootstrap: Bootstrap | None = None,
                 seed_level: bool = True) -> Interval:
    """The interval of a row's value (mean over its seeds) over scenarios and, with 2+ seeds
    and `seed_level`, seeds."""
    seeds, samples = _row_matrix(row)
    ids = check_same_scenarios({f"seed {s}": x for s, x in zip(seeds, samples, strict=True)})
    boot = bootstrap or Bootstrap(len(ids))
    point = _point(samples)
    (stats,) = boot.statistics([samples])
    with_seeds = seed_level and len(seeds) > 1
    groups = [(stats, point, 1.0)] if with_seeds else []
    with np.errstate(invalid="ignore"):
        resampled, _, _ = _two_level(float(point.mean()), stats.mean(axis=1), groups, boot,
                                     len(ids))
    if len(ids) < 2:  # one scene: no spread to resample
        resampled = np.full(boot.resamples, np.nan)
    lo, hi, mdd = _quantiles(resampled, boot.level)
    return Interval(float(point.mean()), lo, hi, boot.level,
                    "seeds and scenarios" if with_seeds else "scenarios", (len(seeds),),
                    len(ids), boot.resamples, boot.seed, None, mdd, comparison=False)


def _two_level(estimate: float, scenario_stat: np.ndarray,
               groups: Sequence[tuple[np.ndarray, np.ndarray, float]], boot: Bootstrap,
               num_scenarios: int) -> tuple[np.ndarray, np.ndarray, list[tuple[float, int]]]:
    """``(resampled [B], scenario part [B], seed terms (s / sqrt(n), n))`` of a two-level
    interval.

    `scenario_stat [B]`: the estimate recomputed under each resample's scenario weights;
    `groups`: ``(resampled per seed [B, n], per-seed values [n], inflation)`` of each seed term
    (a row's seeds, or the per-seed differences of two paired rows; the term's ``s / sqrt(n)``
    is multiplied by the inflation, ``sqrt(1 + n)`` where a one-seed row borrows this row's
    spread: ``s^2 (1 / n + 1)``, still n - 1 df). The seed level adds
    ``se * T_df`` with ``se^2 = sum s^2 / n`` over the groups and ``df`` = n - 1 for one group,
    Welch-Satterthwaite's for two (one t draw: independent t draws per row would be Fisher's
    fiducial interval, measured at 98 % coverage for 3 against 5 seeds). Each ``s^2`` already
    holds the seed-by-scene interaction (the part of each seed's scenario noise that the other
    seeds do not share), so that part is taken out of the scenario level: its variance is the
    mean per-seed resampling variance minus the mean covariance between seeds, divided by n.
    The rest of the scenario level keeps the resamples' shape, with the small-sample
    expansion."""
    deviation = scenario_stat - estimate
    total = float(np.var(deviation)) if np.all(np.isfinite(deviation)) else float("nan")
    shared = total
    terms: list[tuple[float, int]] = []
    for per_seed, point, inflation in groups:
        n = len(point)
        if np.all(np.isfinite(per_seed)):
            cov = np.atleast_2d(np.cov(per_seed, rowvar=False))
            own = float(np.mean(np.diag(cov)))
            across = float((cov.sum() - np.trace(cov)) / (n * (n - 1)))
            shared -= max(0.0, own - across) / n
        terms.append((inflation * float(point.std(ddof=1)) / math.sqrt(n), n))
    seed_part = np.zeros(boot.resamples)
    if terms:
        variance = sum(se ** 2 for se, _ in terms)
        spread = sum(se ** 4 / (n - 1) for se, n in terms)
        df = variance ** 2 / spread if spread > 0 else float(sum(n - 1 for _, n in terms))
        if math.isfinite(df) and variance > 0:
            seed_part = math.sqrt(variance) * boot.t_draws(1, df)
        elif not math.isfinite(variance):
            seed_part = np.full(boot.resamples, np.nan)
    scale = math.sqrt(max(shared, 0.0) / total) if total > 0 else 1.0
    scenario_part = expansion(num_scenarios, boot.level) * scale * deviation
    return estimate + scenario_part + seed_part, scenario_part, terms


def compare_rows(row: Mapping[int, ScenarioValues], reference: Mapping[int, ScenarioValues],
                 bootstrap: Bootstrap | None = None, seed_level: bool = True,
                 paired_scenarios: bool = True, pair_seeds: bool = True,
                 borrow_seed_spread: bool = True) -> Interval:
    """The interval of ``value(row) - value(reference)`` (each the mean over its seeds): the
    paired scenario bootstrap plus, with `seed_level`, the seed level, paired seed by seed when
    both rows have the same seeds and `pair_seeds` (False where the seed numbers are only
    positions), module docstring. With `borrow_seed_spread`, a one-seed side against a
    several-seed side is given the other side's seed spread (an assumption that `sources`
    states; False for a parameter-free row, which has no seed noise). `seed_level=False`
    conditions on the seeds that ran (e.g. an ensemble against its own members).
    `paired_scenarios=False` resamples the reference's scenes independently of the row's (and
    does not pair seeds): what ignoring the pairing would give, for comparison only. Fewer
    than 2 scenes: not computable."""
    seeds_a, a = _row_matrix(row)
    seeds_b, b = _row_matrix(reference)
    named = {f"row seed {s}": x for s, x in zip(seeds_a, a, strict=True)}
    named.update({f"reference seed {s}": x for s, x in zip(seeds_b, b, strict=True)})
    ids = check_same_scenarios(named)
    boot = bootstrap or Bootstrap(len(ids))
    pa, pb = _point(a), _point(b)
    estimate = float(pa.mean() - pb.mean())
    if paired_scenarios:
        sa, sb = boot.statistics([a, b])
    else:
        (sa,), (sb,) = boot.statistics([a]), replace(boot, seed=boot.seed + 1).statistics([b])
    paired = paired_scenarios and pair_seeds and seeds_a == seeds_b and len(seeds_a) > 1
    borrowed = (seed_level and borrow_seed_spread and not paired
                and min(len(pa), len(pb)) == 1 and max(len(pa), len(pb)) > 1)
    groups: list[tuple[np.ndarray, np.ndarray, float]] = []
    if seed_level and paired:
        groups.append((sa - sb, pa - pb, 1.0))
    elif seed_level:
        for stats, point in ((sa, pa), (sb, pb)):
            if len(point) > 1:
                groups.append((stats, point, math.sqrt(1 + len(point)) if borrowed else 1.0))
    with np.errstate(invalid="ignore"):
        resampled, scenario_part, seed_sd = _two_level(
            estimate, sa.mean(axis=1) - sb.mean(axis=1), groups, boot, len(ids))
    if len(ids) < 2:  # one scene: no spread to resample
        resampled = np.full(boot.resamples, np.nan)
    lo, hi, mdd = _quantiles(resampled, boot.level)
    sources = _sources(seed_level, len(seeds_a), len(seeds_b), borrowed)
    interval = Interval(estimate, lo, hi, boot.level, sources, (len(seeds_a), len(seeds_b)),
                        len(ids), boot.resamples, boot.seed, paired if seed_level else False,
                        mdd, resolve_note="one scene: no interval" if len(ids) < 2 else None,
                        p_value=bootstrap_p_value(resampled))
    if interval.verdict != "not resolved":
        return interval
    needed, note = _seeds_to_resolve(estimate, scenario_part, seed_sd, boot.level)
    return Interval(**{**interval.__dict__, "seeds_to_resolve": needed, "resolve_note": note})


def bootstrap_p_value(resampled: np.ndarray) -> float:
    """Two-sided p-value of "no difference" from the resampled differences ``[B]``: ``2
    min((#{<= 0} + 1) / (B + 1), (#{>= 0} + 1) / (B + 1))``, at most 1; NaN when a resample
    is not finite (module docstring)."""
    values = np.asarray(resampled, dtype=np.float64)
    if values.size == 0 or not np.all(np.isfinite(values)):
        return float("nan")
    b = values.size
    below = (np.count_nonzero(values <= 0) + 1) / (b + 1)
    above = (np.count_nonzero(values >= 0) + 1) / (b + 1)
    return float(min(1.0, 2 * min(below, above)))


def holm(p_values: Sequence[float]) -> np.ndarray:
    """Holm's step-down adjusted p-values ``[m]`` of `p_values` ``[m]`` (same order): sorted
    ascending, ``p_(i) (m' - i + 1)`` with its running maximum, at most 1, where ``m'`` counts
    the finite p-values (a NaN stays NaN and does not enlarge the family)."""
    p = np.asarray(p_values, dtype=np.float64)
    out = np.full(p.shape, np.nan)
    finite = np.flatnonzero(np.isfinite(p))
    if finite.size == 0:
        return out
    order = finite[np.argsort(p[finite], kind="stable")]
    m = order.size
    scaled = p[order] * (m - np.arange(m))
    out[order] = np.minimum(1.0, np.maximum.accumulate(scaled))
    return out


def holm_verdicts(intervals: Sequence[Interval],
                  level: float = LEVEL) -> tuple[np.ndarray, list[bool]]:
    """``(adjusted p-values [m], stays resolved [m])`` of one family of comparisons: Holm's
    adjustment of their p-values (NaN where an interval has none), and per interval whether it
    is resolved (better / worse) with its adjusted p-value below ``1 - level`` (module
    docstring)."""
    adjusted = holm([np.nan if i.p_value is None else i.p_value for i in intervals])
    return adjusted, [i.verdict in ("better", "worse") and bool(a < 1 - level)
                      for i, a in zip(intervals, adjusted, strict=True)]


def survives_holm(intervals: Sequence[Interval], level: float = LEVEL) -> list[bool]:
    """Per interval of one family of comparisons: whether it stays resolved after Holm's
    correction (`holm_verdicts`)."""
    return holm_verdicts(intervals, level)[1]


def _sources(seed_level: bool, n_row: int, n_reference: int, borrowed: bool) -> str:
    """What a comparison's interval covers, in words (`Interval.sources`)."""
    if not seed_level or (n_row < 2 and n_reference < 2):
        return "scenarios"
    if n_row >= 2 and n_reference >= 2:
        return "seeds and scenarios"
    if borrowed:
        return ("seeds and scenarios (the one-seed side's seed spread taken as the other "
                "side's)")
    side = "reference" if n_reference >= 2 else "row"
    return (f"scenarios and the {side}'s seeds (the other side has one seed and no seed noise "
            f"of its own in the interval)")


def _seeds_to_resolve(gap: float, scenario_part: np.ndarray, seed_sd: list[tuple[float, int]],
                      level: float) -> tuple[int | None, str | None]:
    """Seeds per row, more than the row has now, at which ``sqrt(h_scen^2 + sum (t_{n-1} se
    sqrt(n_now / n))^2)`` falls below ``|gap|`` (`Interval.seeds_to_resolve`; ``h_scen``: the
    scenario level's reach on the side toward zero), with the reason when there is none."""
    if not seed_sd:
        return None, "seed noise not measured (one seed per row)"
    if not np.all(np.isfinite(scenario_part)):
        return None, "not computable (non-finite values)"
    # the scenario level's reach toward zero (the side of the interval that decides)
    if gap > 0:
        h_scen = -float(np.quantile(scenario_part, 0.5 - level / 2))
    else:
        h_scen = float(np.quantile(scenario_part, 0.5 + level / 2))
    if h_scen >= abs(gap):
        return None, "scenario noise alone is wider than the gap: more scenes, not seeds"
    n = np.arange(2, MAX_SEEDS + 1)
    t = _t_quantiles(level)
    seed_half = sum((t * se * math.sqrt(n_now) / np.sqrt(n)) ** 2 for se, n_now in seed_sd)
    now = max(n_now for _, n_now in seed_sd)
    ok = np.flatnonzero((np.sqrt(h_scen ** 2 + seed_half) < abs(gap)) & (n > now))
    if len(ok):
        return int(n[ok[0]]), None
    return None, f"more than {MAX_SEEDS} seeds"


@functools.lru_cache(maxsize=8)
def _t_quantiles(level: float) -> np.ndarray:
    """``[MAX_SEEDS - 1]`` t quantiles at `level` for n = 2 .. MAX_SEEDS seeds (n - 1 df)."""
    return np.asarray(scipy_stats.t.ppf(0.5 + level / 2, np.arange(1, MAX_SEEDS)))
