"""Statistics of results (`trajbench.evaluation.statistics`): seed summaries, run samples built
from real scoring results, the seeded scenario bootstrap, intervals, verdicts and seed counts.

The coverage of the intervals is measured in tests/evaluation/test_statistics_simulation.py."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import stats as scipy_stats

import trajbench.evaluation.statistics as statistics
from trajbench.datasets.argoverse2 import Av2Adapter
from trajbench.evaluation.ground_truth import GroundTruth, load_ground_truth
from trajbench.evaluation.scoring import merge_scores, score_split, score_store
from trajbench.evaluation.statistics import (
    Bootstrap,
    Interval,
    ScenarioValues,
    StatisticsError,
    bootstrap_p_value,
    check_same_scenarios,
    compare_rows,
    expansion,
    holm,
    row_interval,
    scenario_values,
    seed_summary,
    survives_holm,
)
from trajbench.evaluation.store import PredictionStore, Provenance
from trajbench.scene import TrackCategory

#: how closely the per-scenario values must give the official overall number (relative)
REL = 1e-12


def _ids(n: int) -> np.ndarray:
    return np.array([f"scene{i:03d}" for i in range(n)])


def _sample(values: np.ndarray, counts: np.ndarray | None = None) -> ScenarioValues:
    values = np.asarray(values, dtype=np.float64)
    counts = np.ones(len(values)) if counts is None else np.asarray(counts, np.float64)
    return ScenarioValues(_ids(len(values)), values, counts)


def _close(a: float, b: float, rel: float = REL) -> bool:
    return abs(a - b) <= rel * max(1.0, abs(b))


# --- seed summaries --------------------------------------------------------------------------


def test_seed_summary_matches_the_t_interval() -> None:
    values = [1.0, 2.0, 4.0]
    summary = seed_summary(values)
    assert summary.n == 3
    assert summary.mean == pytest.approx(7 / 3, rel=1e-15)
    # ddof 1: ((4/3)^2 + (1/3)^2 + (5/3)^2) / 2 = 7/3
    assert summary.std == pytest.approx(math.sqrt(7 / 3), rel=1e-14)
    low, high = scipy_stats.t.interval(0.95, df=2, loc=7 / 3, scale=math.sqrt(7 / 3) / math.sqrt(3))
    assert summary.low == pytest.approx(low, rel=1e-12)
    assert summary.high == pytest.approx(high, rel=1e-12)
    t2 = 0.95 / math.sqrt(2 * 0.975 * 0.025)  # t_{0.975} with 2 df: (2p - 1) / sqrt(2p(1-p))
    half = t2 * math.sqrt(7 / 3) / math.sqrt(3)
    assert summary.high - summary.mean == pytest.approx(half, rel=1e-12)
    assert summary.to_dict()["std_ddof"] == 1 and summary.to_dict()["level"] == 0.95

    five = [0.3, 0.1, 0.7, 0.2, 0.4]
    at90 = seed_summary(five, level=0.9)
    sem = float(np.std(five, ddof=1)) / math.sqrt(5)
    assert (at90.low, at90.high) == pytest.approx(
        scipy_stats.t.interval(0.9, df=4, loc=np.mean(five), scale=sem), rel=1e-12)


def test_seed_summary_of_one_value_has_no_spread() -> None:
    one = seed_summary([2.5])
    assert (one.n, one.mean, one.std, one.low, one.high) == (1, 2.5, None, None, None)
    with pytest.raises(StatisticsError, match="no values"):
        seed_summary([])


# --- run samples -----------------------------------------------------------------------------


def test_of_means_drops_nan_keeps_inf_and_sorts() -> None:
    sample = ScenarioValues.of_means(["b", "a", "d", "c"], [1.0, np.nan, 3.0, -np.inf])
    assert sample.scenario_ids.tolist() == ["a", "b", "c", "d"]
    np.testing.assert_array_equal(sample.counts, [0.0, 1.0, 0.0, 1.0])
    np.testing.assert_array_equal(sample.sums, [0.0, 1.0, 0.0, 3.0])
    assert sample.value == 2.0 and sample.num_scenarios == 4

    with_inf = ScenarioValues.of_means(["x", "y", "z"], [1.0, np.inf, np.nan])
    np.testing.assert_array_equal(with_inf.counts, [1.0, 1.0, 0.0])
    assert with_inf.value == np.inf
    assert math.isnan(ScenarioValues.of_means(["x"], [np.nan]).value)  # nothing kept


def test_duplicate_scenarios_and_bad_shapes_are_refused() -> None:
    with pytest.raises(StatisticsError, match="scenario a appears twice"):
        ScenarioValues.of_means(["a", "b", "a"], [1.0, 2.0, 3.0])
    with pytest.raises(StatisticsError, match="do not match 3 scenarios"):
        ScenarioValues(_ids(3), np.zeros(3), np.ones(2))


def test_take_restricts_and_resorts() -> None:
    sample = ScenarioValues.of_means(["d", "b", "a", "c"], [4.0, 2.0, 1.0, 3.0])
    part = sample.take(np.array([3, 0]))  # sorted order: a, b, c, d -> d, a
    assert part.scenario_ids.tolist() == ["a", "d"]
    np.testing.assert_array_equal(part.sums, [1.0, 4.0])
    assert part.value == 2.5
    assert sample.take(np.array([1, 2])).value == 2.5


# --- run samples of real scoring results -------------------------------------------------------


def _cv_store(adapter: Any, root: Path, dataset: str, split: str, steps: int, tmp: Path,
              tracks: str) -> PredictionStore:
    """constant_velocity's predictions of a whole split, read back from the written store."""
    from trajbench.engine.predict import evaluate_model
    from trajbench.registry import PREDICTORS

    model = PREDICTORS.get("constant_velocity").build(future_steps=steps)
    result = evaluate_model(model, Provenance(dataset, split, "constant_velocity"), adapter,
                            root, tmp / "out", tmp / "cache", progress=False, tracks=tracks)
    return PredictionStore.read(result.store_path)


@pytest.fixture(scope="module")
def av2_cv(av2_root: Path, tmp_path_factory: pytest.TempPathFactory) -> PredictionStore:
    """constant_velocity over the 19 real AV2 val scenarios, every agent it predicts."""
    return _cv_store(Av2Adapter(), av2_root, "av2", "val", 60,
                     tmp_path_factory.mktemp("cv-av2"), "all")


@pytest.fixture(scope="module")
def av2_all_gt(av2_root: Path) -> GroundTruth:
    gt, failures = load_ground_truth(Av2Adapter(), av2_root, "val", tracks="all",
                                     progress=False)
    assert failures == []
    return gt


@pytest.fixture(scope="module")
def av1_scores(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """av1 scores of constant_velocity on the 120 real AV1 sample sequences."""
    from trajbench.datasets.argoverse1 import Av1Adapter

    root = shared_data / "av1"
    if not (root / "sample" / "data").is_dir():
        pytest.skip(f"AV1 samples not found under {root}")
    store = _cv_store(Av1Adapter(), root, "av1", "sample", 30,
                      tmp_path_factory.mktemp("cv-av1"), "scored")
    gt, failures = load_ground_truth(Av1Adapter(), root, "sample", tracks="focal",
                                     progress=False)
    assert failures == [] and len(gt) == 120
    return score_store(store, gt, "av1")


def _metrics(scores: dict[str, Any]) -> list[str]:
    names = [name for name in scores["metrics"] if name != "n"]
    assert len(names) >= 10
    return names


def _check_reproduces(scores: dict[str, Any]) -> dict[str, ScenarioValues]:
    """Every metric's run sample gives the overall number to `REL`; the samples by name."""
    samples = {}
    for name in _metrics(scores):
        sample = scenario_values(scores, name, source="cv")
        official = float(scores["metrics"][name])
        assert math.isfinite(official), name
        assert _close(sample.value, official), (name, sample.value, official)
        assert sample.num_scenarios == scores["num_scenarios"]
        samples[name] = sample
    return samples


def test_scenario_values_reproduce_av2_means_over_scored_tracks(av2_cv, av2_gt) -> None:
    scores = score_store(av2_cv, av2_gt, "av2", agents="scored")
    per = scores["per_scenario"]
    assert scores["num_scenarios"] == 19 and scores["num_tracks"] == 62
    assert sum(per["num_tracks"]) == 62 and not any(k.startswith("track_n_") for k in per)
    samples = _check_reproduces(scores)
    for name, sample in samples.items():
        assert sample.counts.sum() == 62, name  # tracks, not scenarios
    # the focal-only mean is another number: the track sums are what was resampled
    focal = ScenarioValues.of_means(per["scenario_ids"], per["min_fde_k6"]).value
    assert not _close(focal, scores["metrics"]["min_fde_k6"], 1e-3)


@pytest.mark.parametrize("protocol", ["av1", "av2"])
def test_scenario_values_reproduce_means_over_scored_tracks_with_missing_tracks(
        av2_cv, av2_gt, protocol) -> None:
    """``--allow-missing`` with some non-focal scored tracks left out of the store: the track
    sums hold the tracks that were scored, and reproduce the overall means (av1's metrics
    over scored tracks too); a scenario whose focal track has no prediction has no
    per-scenario entry, so its tracks' values cannot be resampled: refused, saying why."""
    full = score_store(av2_cv, av2_gt, protocol, agents="scored")
    assert _check_reproduces(full)["min_fde_k6"].counts.sum() == 62
    scored = set(zip(av2_gt.scenario_ids[av2_gt.categories != TrackCategory.FOCAL].tolist(),
                     av2_gt.track_ids[av2_gt.categories != TrackCategory.FOCAL].tolist(),
                     strict=True))
    pairs = list(zip(av2_cv.scenario_ids.tolist(), av2_cv.track_ids.tolist(), strict=True))
    dropped = {p for p in pairs if p in scored}
    dropped = set(sorted(dropped)[::3])  # every third non-focal scored track
    keep = np.array([p not in dropped for p in pairs])
    scores = score_store(av2_cv.take(np.flatnonzero(keep)), av2_gt, protocol,
                         agents="scored", allow_missing=True)
    assert scores["num_tracks"] == 62 - len(dropped) and len(dropped) > 5
    samples = _check_reproduces(scores)
    assert samples["min_fde_k6"].counts.sum() == 62 - len(dropped)
    focal = av2_gt.categories == TrackCategory.FOCAL
    busy = next(s for s in av2_gt.scenario_ids[focal]
                if np.count_nonzero(av2_gt.scenario_ids == s) > 1)  # other scored tracks too
    first = (str(busy), str(av2_gt.track_ids[focal & (av2_gt.scenario_ids == busy)][0]))
    no_focal = np.array([p != first for p in pairs])
    partial = score_store(av2_cv.take(np.flatnonzero(no_focal)), av2_gt, protocol,
                          agents="scored", allow_missing=True)
    assert partial["missing"]["scenarios_without_focal"] == 1
    with pytest.raises(StatisticsError, match="partial: 1 scored scenario.s. have no "
                                              "prediction for their focal track"):
        scenario_values(partial, "min_fde_k6", source="partial")
    assert "scenarios_without_focal" not in scores["missing"]


def test_scenario_values_reproduce_av2_means_over_all_tracks(av2_cv, av2_all_gt) -> None:
    """Every agent: tracks without a future step leave NaN values out (``track_n_``)."""
    scores = score_store(av2_cv, av2_all_gt, "av2", agents="all", allow_missing=True)
    per = scores["per_scenario"]
    assert "track_n_min_fde_k6" in per
    samples = _check_reproduces(scores)
    for name, sample in samples.items():
        kept = scores["num_tracks"] - scores["omitted"][name]
        assert sample.counts.sum() == kept < sum(per["num_tracks"]), name


@pytest.mark.parametrize("protocol", ["av1", "av2"])
def test_scenario_values_reproduce_focal_means(av2_cv, av2_gt, protocol) -> None:
    scores = score_store(av2_cv, av2_gt, protocol)
    samples = _check_reproduces(scores)
    assert all(sample.counts.sum() == 19 for sample in samples.values())


def test_scenario_values_reproduce_av2_multi_and_the_pooled_miss_rate(av2_cv, av2_gt) -> None:
    scores = score_store(av2_cv, av2_gt, "av2_multi")
    names = _metrics(scores)
    assert {"actor_mr_pooled_k6", "actor_mr_pooled_k1", "avg_min_fde_k6"} <= set(names)
    samples = _check_reproduces(scores)
    pooled, mean = samples["actor_mr_pooled_k6"], samples["actor_mr_k6"]
    assert pooled.counts.sum() == 62 and mean.counts.sum() == 19
    assert not _close(pooled.value, mean.value, 1e-3)  # a ratio, not a mean over scenarios
    np.testing.assert_allclose(pooled.sums, np.round(pooled.sums), atol=1e-9)  # whole misses


def test_scenario_values_reproduce_av1_on_the_av1_samples(av1_scores) -> None:
    assert av1_scores["num_scenarios"] == 120
    samples = _check_reproduces(av1_scores)
    assert all(sample.counts.sum() == 120 for sample in samples.values())


def _tampered(scores: dict[str, Any], key: str, index: int, delta: float) -> dict[str, Any]:
    changed = copy.deepcopy(scores)
    changed["per_scenario"][key][index] += delta
    return changed


def test_tampered_values_are_refused(av2_cv, av2_gt) -> None:
    scored = score_store(av2_cv, av2_gt, "av2", agents="scored")
    multi = score_store(av2_cv, av2_gt, "av2_multi")
    focal = score_store(av2_cv, av2_gt, "av1")
    cases = [(scored, "track_sum_min_fde_k6", "min_fde_k6", 0.5),
             (scored, "num_tracks", "min_ade_k6", 1),
             (multi, "actor_mr_k6", "actor_mr_pooled_k6", 0.25),
             (multi, "num_scored", "actor_mr_pooled_k6", 1),
             (multi, "avg_min_fde_k6", "avg_min_fde_k6", 0.1),
             (focal, "min_fde_k6", "min_fde_k6", 1e-6)]
    for scores, key, metric, delta in cases:
        scenario_values(scores, metric)  # the untouched values pass
        with pytest.raises(StatisticsError, match=rf"tampered: the per-scenario values of "
                                                  rf"{metric} give .* not the values that "
                                                  rf"were scored"):
            scenario_values(_tampered(scores, key, 3, delta), metric, source="tampered")
    with pytest.raises(StatisticsError, match=r"cv: no per-scenario 'nope' \(have "):
        scenario_values(focal, "nope", source="cv")
    with pytest.raises(StatisticsError, match="no per-scenario values to resample"):
        scenario_values({"metrics": focal["metrics"]}, "min_fde_k6")


def test_merged_chunks_give_the_track_sums_of_one_call(av2_cv, av2_gt) -> None:
    """Chunks scored one by one and merged (as `score_split` streams them) give the same track
    sums, counts and numbers; one chunk leaves a value out (``track_n_``), the others do not."""
    ids = av2_gt.scenarios()
    valid = av2_gt.valid.copy()
    lost = np.flatnonzero(np.isin(av2_gt.scenario_ids, ids[:5])
                          & (av2_gt.categories == TrackCategory.SCORED))[0]
    valid[lost] = False  # a scored track without a future step: NaN values, left out
    gt = GroundTruth(av2_gt.scenario_ids, av2_gt.track_ids, av2_gt.categories,
                     av2_gt.object_types, av2_gt.future, valid, av2_gt.history,
                     av2_gt.history_valid, av2_gt.cities)
    whole = score_store(av2_cv, gt, "av2", agents="scored")
    assert whole["omitted"]["min_fde_k6"] == 1
    parts = []
    for chunk in (ids[:5], ids[5:10], ids[10:15], ids[15:]):
        part_gt = gt.take(np.flatnonzero(np.isin(gt.scenario_ids, chunk)))
        part_store = av2_cv.take(np.isin(av2_cv.scenario_ids, chunk))
        parts.append(score_store(part_store, part_gt, "av2", agents="scored"))
    assert "track_n_min_fde_k6" in parts[0]["per_scenario"]
    assert all("track_n_min_fde_k6" not in p["per_scenario"] for p in parts[1:])
    merged = merge_scores(parts)
    track_keys = [k for k in whole["per_scenario"] if k.startswith(("track_", "num_tracks"))]
    assert "track_n_min_fde_k6" in track_keys and "track_sum_miss_k6" in track_keys
    for key in ["scenario_ids", *track_keys]:
        assert merged["per_scenario"][key] == whole["per_scenario"][key], key
    for name in _metrics(whole):
        one, chunked = scenario_values(whole, name), scenario_values(merged, name)
        assert _close(chunked.value, whole["metrics"][name]), name
        np.testing.assert_array_equal(chunked.sums, one.sums)
        np.testing.assert_array_equal(chunked.counts, one.counts)
    assert scenario_values(merged, "min_fde_k6").counts.sum() == 61

    multi = merge_scores([score_store(av2_cv.take(np.isin(av2_cv.scenario_ids, chunk)),
                                      av2_gt.take(np.flatnonzero(np.isin(av2_gt.scenario_ids,
                                                                         chunk))),
                                      "av2_multi") for chunk in (ids[:7], ids[7:])])
    pooled = scenario_values(multi, "actor_mr_pooled_k6")
    assert _close(pooled.value, multi["metrics"]["actor_mr_pooled_k6"])
    assert pooled.counts.sum() == 62


def test_streamed_split_scores_give_the_track_sums(av2_cv, av2_gt, av2_root) -> None:
    """`score_split` in chunks of 4 scenarios (5 chunks) against one `score_store` call."""
    whole = score_store(av2_cv, av2_gt, "av2", agents="scored")
    streamed = score_split(av2_cv, Av2Adapter(), av2_root, protocol="av2", agents="scored",
                           progress=False, chunk_scenarios=4)
    for key in ("scenario_ids", "num_tracks", "track_sum_min_fde_k6", "track_sum_miss_k6"):
        assert streamed["per_scenario"][key] == whole["per_scenario"][key], key
    for name in _metrics(whole):
        assert _close(scenario_values(streamed, name).value, whole["metrics"][name]), name


# --- the same scenarios ----------------------------------------------------------------------


def test_check_same_scenarios_names_both_inputs() -> None:
    a = ScenarioValues.of_means(["s1", "s2", "s3"], [1.0, 2.0, 3.0])
    b = ScenarioValues.of_means(["s1", "s2", "s4"], [1.0, 2.0, 3.0])
    c = ScenarioValues.of_means(["s1", "s2"], [1.0, 2.0])
    assert check_same_scenarios({"run A": a, "again": a}).tolist() == ["s1", "s2", "s3"]
    with pytest.raises(StatisticsError) as err:
        check_same_scenarios({"run A": a, "run B": b})
    text = str(err.value)
    assert "\n" not in text and "run A" in text and "run B" in text
    assert text == ("run A covers 3 scenarios and run B 3 (s3 only in run A): they are not "
                    "scored on the same scenarios")
    with pytest.raises(StatisticsError, match=r"^run C covers 2 scenarios and run A 3 "
                                              r"\(s3 only in run A\)"):
        check_same_scenarios({"run C": c, "run A": a})
    with pytest.raises(StatisticsError, match="nothing to compare"):
        check_same_scenarios({})
    with pytest.raises(StatisticsError, match=r"row seed 0 covers 3 .* reference seed 0 2"):
        compare_rows({0: a}, {0: c})


# --- the bootstrap ---------------------------------------------------------------------------


def _weights(boot: Bootstrap) -> np.ndarray:
    return np.concatenate(list(boot.weight_blocks()))


def test_bootstrap_weights_are_seeded_and_sum_to_the_scenarios(monkeypatch) -> None:
    boot = Bootstrap(37, resamples=500, seed=4)
    w = _weights(boot)
    assert w.shape == (500, 37) and w.dtype == np.float64
    np.testing.assert_array_equal(w.sum(axis=1), np.full(500, 37.0))
    assert np.all(w == np.round(w)) and w.min() >= 0
    np.testing.assert_array_equal(_weights(Bootstrap(37, resamples=500, seed=4)), w)
    assert not np.array_equal(_weights(Bootstrap(37, resamples=500, seed=5)), w)
    # each scene is drawn 1 time per resample on average
    assert np.mean(w) == pytest.approx(1.0)

    monkeypatch.setattr(statistics, "BLOCK_ENTRIES", 37 * 64)  # blocks of 64 resamples
    blocks = list(boot.weight_blocks())
    assert [len(b) for b in blocks] == [64] * 7 + [52]
    assert all(np.all(b.sum(axis=1) == 37) for b in blocks)
    np.testing.assert_array_equal(np.concatenate(list(boot.weight_blocks())),
                                  np.concatenate(blocks))


def test_bootstrap_statistics_are_ratios_of_weighted_sums() -> None:
    rng = np.random.default_rng(0)
    s = 23
    counts = [rng.integers(1, 6, s).astype(float) for _ in range(3)]
    samples = [_sample(rng.gamma(2.0, 1.0, s) * c, c) for c in counts]
    boot = Bootstrap(s, resamples=300, seed=9)
    w = _weights(boot)
    first, second = boot.statistics([samples[:2], samples[2:]])
    assert first.shape == (300, 2) and second.shape == (300, 1)
    for stat, sample in ((first[:, 0], samples[0]), (first[:, 1], samples[1]),
                         (second[:, 0], samples[2])):
        direct = np.array([np.dot(row, sample.sums) / np.dot(row, sample.counts) for row in w])
        np.testing.assert_allclose(stat, direct, rtol=1e-13)
    # the point value is the statistic under unit weights
    assert samples[0].value == pytest.approx(np.dot(np.ones(s), samples[0].sums)
                                             / samples[0].counts.sum(), rel=1e-15)

    sums = samples[0].sums.copy()
    sums[5] = np.inf  # a scene with +inf: +inf exactly where a resample draws it
    (with_inf,) = boot.statistics([[_sample(sums, counts[0])]])
    drawn = w[:, 5] > 0
    assert np.all(np.isposinf(with_inf[drawn, 0]))
    finite = np.where(np.arange(s) == 5, 0.0, sums)
    np.testing.assert_allclose(with_inf[~drawn, 0],
                               (w[~drawn] @ finite) / (w[~drawn] @ counts[0]), rtol=1e-13)
    assert 0 < drawn.sum() < 300


def test_bootstrap_t_draws_and_validation() -> None:
    boot = Bootstrap(10, resamples=200, seed=3)
    draws = boot.t_draws(1, 2)
    assert draws.shape == (200,)
    np.testing.assert_array_equal(draws, Bootstrap(10, resamples=200, seed=3).t_draws(1, 2))
    assert not np.array_equal(draws, boot.t_draws(2, 2))
    with pytest.raises(StatisticsError, match="at least 100"):
        Bootstrap(10, resamples=99)
    with pytest.raises(StatisticsError, match="no scenarios"):
        Bootstrap(0)
    with pytest.raises(StatisticsError, match="level"):
        Bootstrap(10, level=0.4)


def test_expansion_is_hesterbergs_factor() -> None:
    def factor(s: int) -> float:
        return (math.sqrt(s / (s - 1)) * scipy_stats.t.ppf(0.975, s - 1)
                / scipy_stats.norm.ppf(0.975))

    assert expansion(256) == pytest.approx(factor(256), rel=1e-12)
    assert expansion(256) == pytest.approx(1.007, abs=5e-4)
    assert expansion(3) == pytest.approx(factor(3), rel=1e-12)
    assert expansion(3) == pytest.approx(2.69, abs=5e-3)
    assert expansion(1) == 1.0
    at90 = (math.sqrt(10 / 9) * scipy_stats.t.ppf(0.95, 9) / scipy_stats.norm.ppf(0.95))
    assert expansion(10, level=0.9) == pytest.approx(at90, rel=1e-12)


# --- intervals -------------------------------------------------------------------------------


def _rows(rng: np.random.Generator, offsets: dict[int, float],
          scene: np.ndarray) -> dict[int, ScenarioValues]:
    """Per seed: the scene values, the seed's offset and its own Gamma(1, 0.5) scene noise."""
    return {i: _sample(scene + offset + rng.gamma(1.0, 0.5, len(scene)))
            for i, offset in offsets.items()}


def test_row_interval_of_one_seed_covers_scenario_noise_only() -> None:
    rng = np.random.default_rng(1)
    s = 300
    values = rng.gamma(2.0, 1.0, s)
    boot = Bootstrap(s, resamples=10_000, seed=2)
    interval = row_interval({7: _sample(values)}, boot)
    assert interval.sources == "scenarios" and interval.comparison is False
    assert interval.verdict == "" and interval.paired is None
    assert interval.estimate == pytest.approx(values.mean(), rel=1e-14)
    assert interval.seeds == (1,) and interval.scenarios == s
    assert (interval.resamples, interval.rng_seed) == (10_000, 2)
    assert interval.low < interval.estimate < interval.high
    # the percentile interval of a mean, expanded: close to the normal interval
    normal = 1.959964 * values.std(ddof=1) / math.sqrt(s) * expansion(s)
    assert interval.half_width == pytest.approx(normal, rel=0.05)
    assert interval.mdd is not None and interval.mdd > interval.half_width
    assert interval.describe() == f"{interval.estimate:.3f} [{interval.low:.3f}, " \
                                  f"{interval.high:.3f}]"


def test_row_interval_of_three_seeds_has_both_levels() -> None:
    rng = np.random.default_rng(2)
    s = 200
    scene = rng.gamma(2.0, 1.0, s)
    row = _rows(rng, {0: 0.0, 1: 0.5, 2: -0.3}, scene)
    boot = Bootstrap(s, resamples=2000, seed=0)
    interval = row_interval(row, boot)
    assert interval.sources == "seeds and scenarios" and interval.seeds == (3,)
    assert interval.verdict == "" and interval.comparison is False
    assert interval.estimate == pytest.approx(np.mean([x.value for x in row.values()]),
                                              rel=1e-14)
    assert row_interval(row, boot, seed_level=False).sources == "scenarios"
    assert row_interval(row, boot, seed_level=False).half_width < interval.half_width

    # without scenario noise the interval is the t-interval over seeds
    flat = {i: _sample(np.full(s, v)) for i, v in enumerate([1.0, 1.5, 3.0])}
    t_row = row_interval(flat, Bootstrap(s, resamples=10_000, seed=1))
    summary = seed_summary([1.0, 1.5, 3.0])
    assert t_row.estimate == pytest.approx(summary.mean, rel=1e-14)
    assert t_row.half_width == pytest.approx((summary.high - summary.low) / 2, rel=0.1)


def test_intervals_verdicts_and_descriptions() -> None:
    def interval(estimate: float, low: float, high: float, comparison: bool = True) -> Interval:
        return Interval(estimate, low, high, 0.95, "scenarios", (1, 1), 10, 100, 0,
                        comparison=comparison)

    assert interval(-1.0, -2.0, -0.5).verdict == "better"
    assert interval(1.0, 0.5, 2.0).verdict == "worse"
    assert interval(0.1, -0.2, 0.4).verdict == "not resolved"
    assert interval(0.0, 0.0, 0.4).verdict == "not resolved"  # touching 0 is not resolved
    assert interval(0.1, np.nan, np.nan).verdict == "not computable"
    assert interval(np.inf, 1.0, 2.0).verdict == "not computable"
    assert interval(1.0, 0.5, 2.0, comparison=False).verdict == ""
    assert interval(0.1234, 0.05, 0.19654).describe() == "+0.123 [+0.050, +0.197] worse"
    assert interval(np.inf, np.nan, np.nan).describe(2) == "+inf (not computable)"
    assert interval(-1.0, -2.0, -0.5).to_dict()["verdict"] == "better"


def test_bootstrap_p_value_counts_both_sides_of_zero() -> None:
    resampled = np.arange(-10.0, 90.0)  # 10 below 0, one at 0, 89 above, B = 100
    assert bootstrap_p_value(resampled) == pytest.approx(2 * 12 / 101, rel=1e-15)
    assert bootstrap_p_value(-resampled) == pytest.approx(2 * 12 / 101, rel=1e-15)
    assert bootstrap_p_value(np.full(99, 3.0)) == pytest.approx(2 / 100, rel=1e-15)
    assert bootstrap_p_value(np.zeros(50)) == 1.0  # capped
    assert math.isnan(bootstrap_p_value(np.array([1.0, np.nan])))
    assert math.isnan(bootstrap_p_value(np.array([])))


def test_the_p_value_and_the_interval_are_the_same_test() -> None:
    """A resolved 95 % interval has p < 0.05 (up to the +1 of each count) and an unresolved
    one p >= 0.05; `compare_rows` and `to_dict` carry it."""
    rng = np.random.default_rng(8)
    s = 120
    scene = rng.gamma(2.0, 1.0, s)
    reference = {0: _sample(scene + rng.normal(0, 0.3, s))}
    for gap, resolved in ((0.3, True), (0.0, False), (-0.25, True)):
        row = {0: _sample(scene + gap + rng.normal(0, 0.3, s))}
        result = compare_rows(row, reference, Bootstrap(s, resamples=2000, seed=4))
        assert (result.verdict != "not resolved") is resolved
        assert result.p_value is not None and result.to_dict()["p_value"] == result.p_value
        assert (result.p_value < 0.05 + 2 / 2001) is resolved
    assert row_interval(reference, Bootstrap(s, resamples=200, seed=4)).p_value is None


def test_holm_adjusts_step_down_and_skips_nan() -> None:
    # sorted 0.005, 0.01, 0.03, 0.04 -> x4, x3, x2, x1 = 0.02, 0.03, 0.06, 0.04 -> running max
    adjusted = holm([0.01, 0.04, 0.03, 0.005])
    np.testing.assert_allclose(adjusted, [0.03, 0.06, 0.06, 0.02], rtol=1e-15)
    with_nan = holm([0.01, np.nan, 0.04])  # a family of 2
    np.testing.assert_allclose(with_nan[[0, 2]], [0.02, 0.04], rtol=1e-15)
    assert math.isnan(with_nan[1])
    assert holm([0.6, 0.7]).tolist() == [1.0, 1.0]
    assert holm([]).shape == (0,)

    def interval(low: float, high: float, p: float | None) -> Interval:
        return Interval((low + high) / 2, low, high, 0.95, "scenarios", (1, 1), 10, 100, 0,
                        p_value=p)

    family = [interval(0.1, 0.5, 0.001), interval(-0.5, -0.01, 0.02),
              interval(-0.1, 0.2, 0.4), interval(0.2, 0.3, None)]
    # adjusted: 0.001 x 3 = 0.003 (kept), 0.02 x 2 = 0.04 (kept), 0.4; no p-value: not kept
    assert survives_holm(family) == [True, True, False, False]
    assert survives_holm(family[:2] + [interval(-0.1, 0.2, 0.021)] * 2) == [True, False,
                                                                              False, False]


def test_compare_rows_is_deterministic_for_a_seed() -> None:
    rng = np.random.default_rng(3)
    s = 150
    scene = rng.gamma(2.0, 1.0, s)
    a = _rows(rng, {0: 0.2, 1: 0.3, 2: 0.1}, scene * 1.1)
    b = _rows(rng, {0: 0.0, 1: 0.1, 2: -0.1}, scene)
    c = _rows(rng, {3: 0.0, 4: 0.1, 5: -0.1, 6: 0.05, 7: 0.0}, scene)
    for reference, paired in ((b, True), (c, False)):
        first = compare_rows(a, reference, Bootstrap(s, resamples=1000, seed=11))
        again = compare_rows(a, reference, Bootstrap(s, resamples=1000, seed=11))
        assert first.to_dict() == again.to_dict()
        assert first.paired is paired and first.sources == "seeds and scenarios"
        other = compare_rows(a, reference, Bootstrap(s, resamples=1000, seed=12))
        assert (other.low, other.high) != (first.low, first.high)
        assert other.estimate == first.estimate
        expected = (np.mean([x.value for x in a.values()])
                    - np.mean([x.value for x in reference.values()]))
        assert first.estimate == pytest.approx(expected, rel=1e-13)
    one = compare_rows({0: a[0]}, {0: b[0]}, Bootstrap(s, resamples=1000, seed=11))
    assert one.sources == "scenarios" and one.paired is False and one.seeds == (1, 1)
    conditional = compare_rows(a, b, Bootstrap(s, resamples=1000, seed=11), seed_level=False)
    assert conditional.sources == "scenarios" and conditional.paired is False


def test_non_finite_values_are_not_computable() -> None:
    s = 50
    values = np.linspace(1.0, 2.0, s)
    broken = values.copy()
    broken[7] = np.inf
    boot = Bootstrap(s, resamples=500, seed=0)
    result = compare_rows({0: _sample(broken)}, {0: _sample(values)}, boot)
    assert result.verdict == "not computable" and result.estimate == np.inf
    assert result.seeds_to_resolve is None
    assert result.describe() == "+inf (not computable)"
    three = compare_rows({i: _sample(broken + i) for i in range(3)},
                         {i: _sample(values) for i in range(3)}, boot)
    assert three.verdict == "not computable"
    own = row_interval({0: _sample(broken)}, boot)
    assert own.estimate == np.inf and math.isnan(own.low) and own.verdict == ""


def test_seeds_to_resolve() -> None:
    s = 100
    # no scenario noise: only the seed level; per-seed differences 0.3, -0.1, 0.1
    # (mean 0.1, std 0.2): the t-interval over 3 seeds is far wider than the gap
    a = {i: _sample(np.full(s, 1.0 + d)) for i, d in enumerate([0.3, -0.1, 0.1])}
    b = {i: _sample(np.full(s, 1.0)) for i in range(3)}
    result = compare_rows(a, b, Bootstrap(s, resamples=2000, seed=0))
    assert result.verdict == "not resolved" and result.estimate == pytest.approx(0.1)
    # the fewest seeds n with t_{n-1} * 0.2 / sqrt(n) < 0.1 (the same spread, the same gap)
    n = next(n for n in range(2, 1000) if scipy_stats.t.ppf(0.975, n - 1) * 0.2 / math.sqrt(n)
             < 0.1)
    assert n == 18
    assert result.seeds_to_resolve == n and result.resolve_note is None

    rng = np.random.default_rng(4)
    scene = rng.gamma(2.0, 1.0, s)
    # big seed noise: per-seed offsets 0.65, -0.25, 0.05 against 0 (mean 0.15, std 0.45)
    noisy_a = _rows(rng, {0: 0.65, 1: -0.25, 2: 0.05}, scene)
    noisy_b = _rows(rng, {0: 0.0, 1: 0.0, 2: 0.0}, scene)
    noisy = compare_rows(noisy_a, noisy_b, Bootstrap(s, resamples=2000, seed=1))
    assert noisy.verdict == "not resolved" and noisy.sources == "seeds and scenarios"
    assert isinstance(noisy.seeds_to_resolve, int) and noisy.seeds_to_resolve > 3
    assert noisy.resolve_note is None

    one = compare_rows({2: noisy_a[2]}, {2: noisy_b[2]}, Bootstrap(s, resamples=2000, seed=1))
    assert one.verdict == "not resolved"
    assert one.seeds_to_resolve is None
    assert one.resolve_note == "seed noise not measured (one seed per row)"

    # a gap far below the scenario noise that every seed shares: more seeds would not help
    shared = rng.standard_normal(s)
    shared -= shared.mean()  # the scene-by-scene differences average to 0 exactly
    wide_a = {i: _sample(scene + shared + 0.01 + d) for i, d in enumerate([0.0, 2e-3, 1e-3])}
    wide_b = {i: _sample(scene) for i in range(3)}
    wide = compare_rows(wide_a, wide_b, Bootstrap(s, resamples=2000, seed=1))
    assert wide.verdict == "not resolved" and wide.seeds_to_resolve is None
    assert wide.resolve_note == ("scenario noise alone is wider than the gap: more scenes, "
                                 "not seeds")

    resolved = compare_rows(noisy_a, {i: _sample(x.sums - 5.0) for i, x in noisy_b.items()},
                            Bootstrap(s, resamples=2000, seed=1))
    assert resolved.verdict == "worse"
    assert resolved.seeds_to_resolve is None and resolved.resolve_note is None
