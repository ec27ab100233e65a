"""Acceptance simulations of `trajbench.evaluation.statistics`: do the intervals of
`compare_rows` cover a known true difference 95 % of the time?

Each experiment draws the per-scenario values of two rows from a model whose true difference
is known analytically, builds the 95 % interval of ``row - reference`` and records whether it
covers the truth. To fit in CI each experiment has **200 scenes** and **1,000 bootstrap
resamples** (not the default 10,000); a design runs **2,000 experiments** (the width study
500), so a measured coverage has a standard error of 0.5 %: 95 ± 2 % is 4 standard errors.
Data come from ``np.random.default_rng(<fixed seed>)``, the resampling of experiment ``e``
from ``Bootstrap(seed=e)``: every number below is the same on every run.

The model (realistic, skewed): scene difficulty ``u_s ~ Gamma(2, 1)`` (mean 2); row ``r``,
seed ``i``, scene ``s``::

    x = u_s * (1 + g_r) + mu_r + c_i + a_ri + e_ris

``g = (0.1, 0)`` scales the scene effect by row (it does not cancel in the difference),
``c_i ~ N(0, 0.05)`` is shared by the two rows' runs of seed id ``i``, ``a_ri ~ N(0, 0.05)``
is the row's own seed effect, ``e ~ Gamma(1, 0.5) - 0.5`` the seed-by-scene noise (mean 0).
The truth is the population difference ``E[x_A - x_B] = E[u] (g_A - g_B) + mu_A - mu_B``
(``c``, ``a`` and ``e`` have mean 0): 0.25 with ``mu = (0.05, 0)``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from trajbench.evaluation.statistics import (
    Bootstrap,
    Interval,
    ScenarioValues,
    compare_rows,
    survives_holm,
)

SCENES = 200
RESAMPLES = 1000
EXPERIMENTS = 2000
#: the coverage every design must reach: 95 ± 2 %
TARGET, SLACK = 0.95, 0.02

MEAN_U = 2.0  # E[Gamma(2, 1)]
G = (0.1, 0.0)
MU = (0.05, 0.0)
SEED_SD = 0.05
SHARED_SD = 0.05
TRUE_GAP = MEAN_U * (G[0] - G[1]) + MU[0] - MU[1]

IDS = np.array([f"s{i:04d}" for i in range(SCENES)])  # ascending: no re-sorting needed
ONES = np.ones(SCENES)

Row = dict[int, ScenarioValues]


@pytest.fixture(autouse=True, scope="module")
def _one_blas_thread() -> Iterator[None]:
    """One BLAS thread: the bootstrap's small matrix products are several times slower when
    BLAS threads compete for the two cores of CI (and with pytest-xdist's other worker)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
        limits: contextlib.AbstractContextManager = contextlib.nullcontext()
    else:
        limits = threadpool_limits(1)
    with limits:
        yield


def _values(values: np.ndarray, counts: np.ndarray = ONES) -> ScenarioValues:
    return ScenarioValues(IDS, values, counts)


def _rows(rng: np.random.Generator, seeds: tuple[tuple[int, ...], tuple[int, ...]],
          mu: tuple[float, float] = MU, seed_sd: float = SEED_SD,
          shared_sd: float = SHARED_SD) -> tuple[Row, Row]:
    """One experiment of the module's model: (row A, row B) over the same scenes."""
    u = rng.gamma(2.0, 1.0, SCENES)
    shared = {i: rng.normal(0.0, shared_sd) for i in sorted(set(seeds[0]) | set(seeds[1]))}
    rows: list[Row] = []
    for r, row_seeds in enumerate(seeds):
        row: Row = {}
        for i in row_seeds:
            noise = rng.gamma(1.0, 0.5, SCENES) - 0.5
            row[i] = _values(u * (1 + G[r]) + mu[r] + shared[i] + rng.normal(0.0, seed_sd)
                             + noise)
        rows.append(row)
    return rows[0], rows[1]


def _experiments(make: Callable[[np.random.Generator], tuple[Row, Row]], data_seed: int,
                 n: int = EXPERIMENTS, **options: bool) -> list[Interval]:
    rng = np.random.default_rng(data_seed)
    out = []
    for e in range(n):
        row, reference = make(rng)
        out.append(compare_rows(row, reference, Bootstrap(SCENES, RESAMPLES, seed=e),
                                **options))
    return out


def _check_coverage(intervals: list[Interval], truth: float, what: str) -> float:
    low = np.array([x.low for x in intervals])
    high = np.array([x.high for x in intervals])
    covered = float(np.mean((low <= truth) & (truth <= high)))
    below, above = int(np.sum(truth < low)), int(np.sum(truth > high))
    assert abs(covered - TARGET) <= SLACK, (
        f"{what}: the 95 % intervals cover the true value {truth:.5g} in {covered:.2%} of "
        f"{len(intervals)} experiments (want {TARGET:.0%} ± {SLACK:.0%}; truth below the "
        f"interval {below} times, above {above})")
    return covered


# --- coverage of a known difference ------------------------------------------------------------


def test_coverage_one_seed_per_row() -> None:
    """(a) One seed per row, no seed noise: the interval covers scenario noise only."""
    intervals = _experiments(
        lambda rng: _rows(rng, ((0,), (0,)), seed_sd=0.0, shared_sd=0.0), data_seed=101)
    assert all(x.sources == "scenarios" for x in intervals)
    _check_coverage(intervals, TRUE_GAP, "one seed per row")


def test_coverage_three_paired_seeds() -> None:
    """(b) Three seeds per row with the same seed ids: paired seed by seed."""
    intervals = _experiments(lambda rng: _rows(rng, ((0, 1, 2), (0, 1, 2))), data_seed=102)
    assert all(x.paired and x.sources == "seeds and scenarios" for x in intervals)
    _check_coverage(intervals, TRUE_GAP, "3 paired seeds per row")


def test_coverage_different_seed_sets() -> None:
    """(c) Rows with different seed sets (3 vs 5 seeds): one Welch-Satterthwaite seed term."""
    intervals = _experiments(lambda rng: _rows(rng, ((0, 1, 2), (3, 4, 5, 6, 7))),
                             data_seed=103)
    assert all(x.paired is False and x.sources == "seeds and scenarios" for x in intervals)
    _check_coverage(intervals, TRUE_GAP, "3 vs 5 unpaired seeds")


# --- no difference -----------------------------------------------------------------------------


def test_no_true_difference_is_not_resolved() -> None:
    """The scene effect still differs by row (g = 0.1 vs 0), the offsets make up for it on
    average: ``mu_B - mu_A = E[u] * 0.1``, a true difference of exactly 0."""
    mu = (0.0, MEAN_U * (G[0] - G[1]))
    intervals = _experiments(lambda rng: _rows(rng, ((0, 1, 2), (0, 1, 2)), mu=mu),
                             data_seed=104)
    verdicts = [x.verdict for x in intervals]
    rate = verdicts.count("not resolved") / len(verdicts)
    assert rate >= 0.93, (
        f"no true difference: 'not resolved' in {rate:.2%} of {len(verdicts)} experiments "
        f"(want >= 93 %; better {verdicts.count('better')}, worse {verdicts.count('worse')})")
    _check_null_p_values(intervals)


def _check_null_p_values(intervals: list[Interval]) -> None:
    """With no true difference the p-values are close to uniform, agree with the verdicts,
    and Holm's correction keeps the family-wise error of families of 4 comparisons at 5 %
    where the uncorrected verdicts resolve at least one in about 1 - 0.95^4 = 18.5 %."""
    p = np.array([x.p_value for x in intervals], dtype=np.float64)
    resolved = np.array([x.verdict != "not resolved" for x in intervals])
    for cut in (0.05, 0.2, 0.5):
        share = float(np.mean(p < cut))
        assert abs(share - cut) <= 0.03, f"P(p < {cut}) = {share:.3f} under no difference"
    # p < 0.05 and a resolved interval are one test, up to the resamples' granularity
    mismatch = float(np.mean(resolved != (p < 0.05)))
    assert mismatch <= 0.005, f"p < 0.05 and the verdict disagree in {mismatch:.2%}"
    families = [intervals[i:i + 4] for i in range(0, len(intervals), 4)]
    corrected = np.mean([any(survives_holm(f)) for f in families])
    uncorrected = np.mean([any(x.verdict != "not resolved" for x in f) for f in families])
    assert corrected <= 0.05 + 0.02, (
        f"Holm: at least one of 4 null comparisons resolved in {corrected:.2%} of "
        f"{len(families)} families (want <= 5 % + 2 %)")
    assert uncorrected >= 0.12, f"uncorrected family-wise error {uncorrected:.2%}"


# --- pairing over scenarios --------------------------------------------------------------------


def test_paired_scenarios_give_narrower_intervals_on_correlated_rows() -> None:
    """Two rows that share most of each scene's difficulty (``x_A = 1.1 u + 0.05 + e_A``,
    ``x_B = u + e_B``, ``e ~ Gamma(1, 0.2) - 0.2``): the paired bootstrap cancels the shared
    part, the unpaired one (``paired_scenarios=False``) does not. 500 experiments."""
    rng = np.random.default_rng(105)
    ratios = []
    for e in range(500):
        u = rng.gamma(2.0, 1.0, SCENES)
        a = {0: _values(u * 1.1 + 0.05 + rng.gamma(1.0, 0.2, SCENES) - 0.2)}
        b = {0: _values(u + rng.gamma(1.0, 0.2, SCENES) - 0.2)}
        boot = Bootstrap(SCENES, RESAMPLES, seed=e)
        paired = compare_rows(a, b, boot)
        unpaired = compare_rows(a, b, boot, paired_scenarios=False)
        assert paired.estimate == unpaired.estimate
        ratios.append(paired.half_width / unpaired.half_width)
    median, worst = float(np.median(ratios)), float(np.max(ratios))
    assert median < 0.5 and worst < 1.0, (
        f"paired / unpaired interval width: median {median:.3f}, largest {worst:.3f} over "
        f"{len(ratios)} experiments (want a median < 0.5 and every one < 1)")


# --- ratio metrics and miss indicators -----------------------------------------------------------

#: scored tracks per scene: 1..5, uniformly; scenes with more tracks are harder
TRACKS = np.arange(1, 6)
HARDER = 1 + 0.2 * (TRACKS - 3)
LAMBDA = (0.5, 0.4)  # miss hazard per unit of difficulty, by row


def _scene_difficulty(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(tracks [S], u [S])``: ``u = G * (1 + 0.2 (n - 3))``, ``G ~ Gamma(2, 1)``."""
    n = rng.integers(1, 6, SCENES).astype(np.float64)
    return n, rng.gamma(2.0, 1.0, SCENES) * (1 + 0.2 * (n - 3))


def _miss_rate(lam: float, pooled: bool) -> float:
    """The population miss rate of a row: a track misses with probability ``1 - exp(-lam u)``,
    and ``E[exp(-lam c G)] = (1 + lam c)^-2`` for ``G ~ Gamma(2, 1)``; pooled over tracks
    (weights n) or a mean over scenes (one indicator per scene)."""
    rate = 1 - (1 + lam * HARDER) ** -2.0
    weights = TRACKS if pooled else np.ones_like(TRACKS)
    return float(np.sum(weights * rate) / np.sum(weights))


def _ratio_error(sums: np.ndarray, counts: np.ndarray, truth: float) -> float:
    """``|sum(sums) / sum(counts) - truth|`` in standard errors of the ratio (delta method)."""
    ratio = sums.sum() / counts.sum()
    se = np.std(sums - ratio * counts) / (counts.mean() * np.sqrt(len(sums)))
    return float(abs(ratio - truth) / se)


def test_true_values_of_the_ratio_designs() -> None:
    """The analytic truths below agree with a sample of 2 million scenes (4 standard errors)."""
    rng = np.random.default_rng(7)
    m = 2_000_000
    n = rng.integers(1, 6, m).astype(np.float64)
    u = rng.gamma(2.0, 1.0, m) * (1 + 0.2 * (n - 3))
    assert _ratio_error(n * u, n, _track_mean_u()) < 4
    misses = rng.binomial(n.astype(np.int64), 1 - np.exp(-LAMBDA[0] * u)).astype(np.float64)
    assert _ratio_error(misses, n, _miss_rate(LAMBDA[0], True)) < 4
    focal = (rng.random(m) < 1 - np.exp(-LAMBDA[1] * u)).astype(np.float64)
    assert _ratio_error(focal, np.ones(m), _miss_rate(LAMBDA[1], False)) < 4


def _track_mean_u() -> float:
    """``E[n u] / E[n]`` over tracks: ``E[G] = 2`` times ``sum(n (1 + 0.2 (n - 3))) / sum(n)``
    (= 6.8 / 3), not the scene mean ``E[u] = 2``: scenes with more tracks weigh more."""
    return MEAN_U * float(np.sum(TRACKS * HARDER) / np.sum(TRACKS))


def test_coverage_of_a_mean_over_tracks() -> None:
    """A ratio metric like AV2 ``--tracks scored``: per scene the sum of its 1..5 tracks'
    errors ``n (u (1 + g_r) + mu_r) + sum of n Gamma(1, 0.5) - 0.5`` and its track count; the
    truth is the ratio of expectations ``E[n u] / E[n] (g_A - g_B) + mu_A - mu_B``."""
    def make(rng: np.random.Generator) -> tuple[Row, Row]:
        n, u = _scene_difficulty(rng)
        rows = []
        for r in range(2):
            sums = n * (u * (1 + G[r]) + MU[r]) + rng.gamma(n, 0.5) - 0.5 * n
            rows.append({0: _values(sums, n)})
        return rows[0], rows[1]

    truth = _track_mean_u() * (G[0] - G[1]) + MU[0] - MU[1]
    assert truth == pytest.approx(6.8 / 3 * 0.1 + 0.05, rel=1e-12)
    _check_coverage(_experiments(make, data_seed=106), truth, "mean over tracks (ratio)")


def test_coverage_of_a_miss_rate_pooled_over_tracks() -> None:
    """A 0/1 miss per track pooled over the 1..5 tracks of each scene (like
    ``actor_mr_pooled_k6``): per scene its misses and its track count."""
    def make(rng: np.random.Generator) -> tuple[Row, Row]:
        n, u = _scene_difficulty(rng)
        rows = []
        for lam in LAMBDA:
            misses = rng.binomial(n.astype(np.int64), 1 - np.exp(-lam * u))
            rows.append({0: _values(misses.astype(np.float64), n)})
        return rows[0], rows[1]

    truth = _miss_rate(LAMBDA[0], True) - _miss_rate(LAMBDA[1], True)
    _check_coverage(_experiments(make, data_seed=107), truth, "pooled miss rate")


def test_coverage_of_a_miss_indicator() -> None:
    """One 0/1 miss per scene (like ``miss_k6`` of the focal track), a mean over scenes."""
    def make(rng: np.random.Generator) -> tuple[Row, Row]:
        _, u = _scene_difficulty(rng)
        rows = []
        for lam in LAMBDA:
            missed = rng.random(SCENES) < 1 - np.exp(-lam * u)
            rows.append({0: _values(missed.astype(np.float64))})
        return rows[0], rows[1]

    truth = _miss_rate(LAMBDA[0], False) - _miss_rate(LAMBDA[1], False)
    _check_coverage(_experiments(make, data_seed=108), truth, "miss indicator")


# --- few scenes (the hard-samples subsets) and a one-seed row against three seeds ---------------


def _small_rows(rng: np.random.Generator, scenes: int, seeds: tuple[tuple[int, ...], ...],
                seed_sd: float) -> tuple[Row, Row]:
    """The module's model (no shared seed effect) over `scenes` scenes."""
    ids = np.array([f"s{i:04d}" for i in range(scenes)])
    u = rng.gamma(2.0, 1.0, scenes)
    rows: list[Row] = []
    for r, row_seeds in enumerate(seeds):
        row: Row = {}
        for i in row_seeds:
            x = (u * (1 + G[r]) + MU[r] + rng.normal(0.0, seed_sd)
                 + rng.gamma(1.0, 0.5, scenes) - 0.5)
            row[i] = ScenarioValues(ids, x, np.ones(scenes))
        rows.append(row)
    return rows[0], rows[1]


@pytest.mark.parametrize("scenes", [3, 13])
def test_coverage_on_the_few_scenes_of_a_hard_subset(scenes: int) -> None:
    """3 and 13 scenes (the top 1 % and 5 % of 256): the small-sample expansion keeps the
    percentile interval at 95 ± 2 % (unexpanded it is far narrower at 3 scenes)."""
    rng = np.random.default_rng(300 + scenes)
    intervals = []
    for e in range(EXPERIMENTS):
        row, reference = _small_rows(rng, scenes, ((0,), (0,)), 0.0)
        intervals.append(compare_rows(row, reference, Bootstrap(scenes, RESAMPLES, seed=e)))
    _check_coverage(intervals, TRUE_GAP, f"{scenes} scenes, one seed")


def test_coverage_of_a_one_seed_row_against_three_seeds() -> None:
    """A learned row with one finished seed against a 3-seed reference, the same seed spread:
    it borrows the reference's spread (said in `sources`) and keeps 95 ± 2 %."""
    rng = np.random.default_rng(404)
    intervals = []
    for e in range(EXPERIMENTS):
        row, reference = _small_rows(rng, SCENES, ((0,), (1, 2, 3)), 0.2)
        intervals.append(compare_rows(row, reference, Bootstrap(SCENES, RESAMPLES, seed=e)))
    assert intervals[0].sources == ("seeds and scenarios (the one-seed side's seed spread "
                                    "taken as the other side's)")
    _check_coverage(intervals, TRUE_GAP, "1 seed against 3 seeds, borrowed spread")
