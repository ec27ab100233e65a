"""Scores of prediction stores (AV1 / AV2 / AV2 multi-world) against the official definitions."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from stores import noisy_store, oracle_store

from trajbench.data.batch import SceneDataset, collate_scenes
from trajbench.data.preprocess import preprocess
from trajbench.datasets.synthetic_source import SyntheticAdapter
from trajbench.evaluation.scoring import CoverageError, score_split, score_store, score_summary
from trajbench.evaluation.store import PredictionStore, Provenance
from trajbench.forecast import forecast_to_city
from trajbench.metrics import displacement_metrics, hardest_subsets, world_metrics
from trajbench.registry import PREDICTORS
from trajbench.scene import TrackCategory

# --- scores ----------------------------------------------------------------------------------


@pytest.mark.parametrize("protocol", ["av1", "av2"])
def test_oracle_store_scores_zero(av2_gt, protocol):
    store = oracle_store(av2_gt)
    res = score_store(store, av2_gt, protocol)
    m = res["metrics"]
    assert res["num_scenarios"] == m["n"] == 19
    for key in ("min_fde_k6", "min_ade_k6", "miss_k6", "min_fde_k1", "min_ade_k1", "miss_k1"):
        assert m[key] == 0.0, key
    focal = store.focal()
    p0 = focal.probs[:, 0]
    assert m["brier_min_fde_k6"] == pytest.approx(np.mean((1 - p0) ** 2), abs=1e-15)
    expected_k1 = 0.0 if protocol == "av1" else np.mean((1 - p0) ** 2)  # renormalised to 1
    assert m["brier_min_fde_k1"] == pytest.approx(expected_k1, abs=1e-15)
    assert res["missing"] == {"scenarios": [], "tracks": 0, "scenarios_dropped": [],
                              "not_in_ground_truth": []}
    assert sum(c["n"] for c in res["breakdowns"]["city"].values()) == 19
    json.loads(json.dumps(res))  # JSON-able


def test_score_equals_metric_core(av2_gt):
    store = noisy_store(av2_gt, seed=3)
    res = score_store(store, av2_gt, "av1", groups=())
    focal = store.focal()
    gt_rows = np.flatnonzero(av2_gt.categories == TrackCategory.FOCAL)
    direct = displacement_metrics(torch.from_numpy(focal.trajs),
                                  torch.from_numpy(av2_gt.future[gt_rows]),
                                  torch.from_numpy(focal.probs), k=(6, 1), renormalize=True)
    per = res["per_scenario"]
    assert per["scenario_ids"] == focal.scenario_ids.tolist()
    for name, values in direct.items():
        np.testing.assert_array_equal(per[name], values.numpy())
        assert res["metrics"][name] == pytest.approx(float(values.mean()), rel=1e-14)
    assert res["breakdowns"] == {}


def test_av2_single_agent_matches_av2_api(av2_gt):
    from av2.datasets.motion_forecasting.eval import metrics as av2m

    store = noisy_store(av2_gt, seed=5)
    res = score_store(store, av2_gt, "av2")
    focal = store.focal()
    gt_rows = np.flatnonzero(av2_gt.categories == TrackCategory.FOCAL)
    expect: dict[str, list[float]] = {key: [] for key in (
        "min_fde_k6", "min_ade_k6", "brier_min_fde_k6", "miss_k6", "min_fde_k1",
        "brier_min_fde_k1")}
    for pred, prob, gt in zip(focal.trajs, focal.probs, av2_gt.future[gt_rows], strict=True):
        fde = av2m.compute_fde(pred, gt)
        ade = av2m.compute_ade(pred, gt)
        brier = av2m.compute_brier_fde(pred, gt, prob)
        best = int(np.argmin(fde))
        top = int(np.argmax(prob))
        expect["min_fde_k6"].append(fde[best])
        expect["min_ade_k6"].append(ade[best])
        expect["brier_min_fde_k6"].append(brier[best])
        expect["miss_k6"].append(float(av2m.compute_is_missed_prediction(pred, gt)[best]))
        expect["min_fde_k1"].append(fde[top])
        expect["brier_min_fde_k1"].append(brier[top])
    for key, values in expect.items():
        np.testing.assert_allclose(res["per_scenario"][key], values, rtol=1e-12, atol=1e-12)
        assert res["metrics"][key] == pytest.approx(np.mean(values), rel=1e-12)


def test_multi_world_matches_av2_api(av2_gt):
    from av2.datasets.motion_forecasting.eval import metrics as av2m

    store = noisy_store(av2_gt, seed=7)
    res = score_store(store, av2_gt, "av2_multi", k=(6,))
    per = res["per_scenario"]
    assert per["scenario_ids"] == av2_gt.scenarios().tolist()
    for i, sid in enumerate(per["scenario_ids"]):
        rows = np.flatnonzero(store.scenario_ids == sid)
        pred, gt = store.trajs[rows], av2_gt.future[np.flatnonzero(av2_gt.scenario_ids == sid)]
        prob = store.probs[rows[store.categories[rows] == TrackCategory.FOCAL][0]]
        world_fde = av2m.compute_world_fde(pred, gt)
        best = int(np.argmin(world_fde))
        assert per["best_world_k6"][i] == best
        assert per["avg_min_fde_k6"][i] == pytest.approx(world_fde[best], rel=1e-12)
        assert per["avg_min_ade_k6"][i] == pytest.approx(
            av2m.compute_world_ade(pred, gt)[best], rel=1e-12)
        assert per["actor_mr_k6"][i] == pytest.approx(
            av2m.compute_world_misses(pred, gt).mean(0)[best])
        assert per["avg_brier_min_fde_k6"][i] == pytest.approx(
            av2m.compute_world_brier_fde(pred, gt, prob)[best], rel=1e-12)
        assert per["num_scored"][i] == len(rows)
    assert res["metrics"]["n"] == 19
    pooled = np.sum(np.array(per["actor_mr_k6"]) * per["num_scored"]) / sum(per["num_scored"])
    assert res["metrics"]["actor_mr_pooled_k6"] == pytest.approx(pooled, rel=1e-12)

    oracle = score_store(oracle_store(av2_gt), av2_gt, "av2_multi")["metrics"]
    assert oracle["avg_min_fde_k6"] == 0.0 and oracle["actor_mr_k6"] == 0.0
    assert oracle["avg_min_fde_k1"] == 0.0  # mode 0 is the most probable world


def test_world_budget_keeps_the_most_probable_worlds(av2_gt):
    store = noisy_store(av2_gt, seed=9)
    res = score_store(store, av2_gt, "av2_multi", k=(2,), groups=())
    pad = store.padded(av2_gt.scenarios())
    focal_rows = pad.rows[pad.categories == TrackCategory.FOCAL]
    world_p = torch.from_numpy(store.probs[focal_rows])
    top = torch.sort(world_p, dim=1, descending=True, stable=True).indices[:, :2]
    gt_pad = av2_gt.future[pad.rows.clip(0)]  # the ground truth has the store's row order
    pred = torch.from_numpy(pad.trajs).gather(2, top[:, None, :, None, None].expand(
        -1, pad.trajs.shape[1], 2, 60, 2))
    direct = world_metrics(pred, torch.from_numpy(gt_pad), world_p.gather(1, top),
                           torch.from_numpy(pad.mask))
    np.testing.assert_array_equal(res["per_scenario"]["avg_brier_min_fde_k2"],
                                  direct["avg_brier_min_fde"].numpy())


def test_missing_predictions(av2_gt):
    store = oracle_store(av2_gt)
    gone = store.scenarios()[:2]
    keep = ~((store.categories == TrackCategory.FOCAL) & np.isin(store.scenario_ids, gone))
    partial = store.take(keep)
    with pytest.raises(ValueError, match=r"2 track\(s\) to score \(focal\) have no prediction"):
        score_store(partial, av2_gt, "av1")
    res = score_store(partial, av2_gt, "av1", allow_missing=True)
    assert res["num_scenarios"] == 17
    assert res["missing"]["scenarios"] == gone.tolist() and res["missing"]["tracks"] == 2
    assert res["missing"]["scenarios_dropped"] == gone.tolist()
    assert len(res["per_scenario"]["scenario_ids"]) == 17
    with pytest.raises(ValueError, match="no prediction"):
        score_store(partial, av2_gt, "av2_multi")
    multi = score_store(partial, av2_gt, "av2_multi", allow_missing=True)
    assert multi["num_scenarios"] == 17 and multi["missing"]["scenarios_dropped"] == gone.tolist()

    fewer = av2_gt.take(~np.isin(av2_gt.scenario_ids, gone))
    res = score_store(store, fewer, "av2")
    assert res["missing"]["not_in_ground_truth"] == gone.tolist()
    assert res["num_scenarios"] == 17
    with pytest.raises(ValueError, match="protocol"):
        score_store(store, av2_gt, "av3")


def test_end_to_end_synthetic_constant_velocity(synth_root, synth_gt, tmp_path):
    adapter = SyntheticAdapter()
    report = preprocess(adapter, synth_root, "val", tmp_path / "cache", progress=False)
    dataset = SceneDataset(report.cache_dir, mirror_mode="fixed", mirror_prob=0.5, seed=1)
    batch = collate_scenes([dataset[i] for i in range(len(dataset))])
    assert batch["scene", "mirrored"].any()  # the un-mirroring is part of the path
    model = PREDICTORS.get("constant_velocity").build()
    with torch.no_grad():
        forecast = model(batch)
    city = forecast_to_city(forecast, batch)
    store = PredictionStore.from_batch(city, forecast.probs, batch["agents", "mask"],
                                       batch["agents", "category"], batch["meta"],
                                       Provenance("synthetic", "val", "constant_velocity"))
    store = PredictionStore.read(store.write(tmp_path / "cv.parquet", "float64"))  # frames
    assert len(store) == int(batch["agents", "mask"].sum())
    gt, _ = synth_gt
    res = score_store(store, gt, "av1")

    focal = batch["agents", "category"] == TrackCategory.FOCAL
    local = displacement_metrics(forecast.trajs[focal].double(),
                                 batch["agents", "future"][focal].double(),
                                 forecast.probs[focal].double(), k=(6, 1),
                                 valid=batch["agents", "future_mask"][focal])
    order = np.argsort([m["scenario_id"] for m in batch["meta"]], kind="stable")
    assert res["per_scenario"]["scenario_ids"] == [batch["meta"][i]["scenario_id"]
                                                   for i in order]
    for name in ("min_fde_k6", "min_ade_k6", "min_fde_k1", "brier_min_fde_k6"):
        np.testing.assert_allclose(res["per_scenario"][name], local[name].numpy()[order],
                                   atol=5e-6, err_msg=name)

    # every kept agent, scored on its valid future steps (tracks dropped by actor selection
    # have no prediction: allowed and reported)
    every = score_store(store, gt, "av1", agents="all", allow_missing=True,
                        groups=("category", "object_type"))
    mask = batch["agents", "mask"]
    local = displacement_metrics(forecast.trajs[mask].double(),
                                 batch["agents", "future"][mask].double(),
                                 forecast.probs[mask].double(), k=6,
                                 valid=batch["agents", "future_mask"][mask])["min_fde"]
    assert every["metrics"]["min_fde_k6"] == pytest.approx(float(local.nanmean()), abs=5e-6)
    assert every["missing"]["tracks"] == len(gt) - len(store)
    assert set(every["breakdowns"]["category"]) <= {"focal", "unscored"}

    subsets = hardest_subsets(np.array(res["per_scenario"]["min_fde_k6"]),
                              res["per_scenario"]["scenario_ids"], percents=(50,))
    assert len(subsets[50]) == 3


def test_chunking_changes_no_result(av2_gt, monkeypatch):
    import trajbench.evaluation.scoring as scoring

    a = noisy_store(av2_gt, seed=1)
    whole = score_store(a, av2_gt, "av2_multi")
    monkeypatch.setattr(scoring, "WORLD_CHUNK", 4)
    assert score_store(a, av2_gt, "av2_multi")["per_scenario"] == whole["per_scenario"]


# --- non-finite predictions ------------------------------------------------------------------


def _with_nan(store: PredictionStore, row: int, modes=slice(None), step=slice(None)):
    trajs = store.trajs.copy()
    trajs[row, modes, step] = np.nan
    return PredictionStore(store.scenario_ids, store.track_ids, store.categories, trajs,
                           store.probs, store.provenance)


def test_non_finite_predictions_are_counted_per_metric(av2_gt):
    from trajbench.evaluation.results import dumps_strict

    store = oracle_store(av2_gt)
    focal = np.flatnonzero(store.categories == TrackCategory.FOCAL)
    broken = _with_nan(store, focal[4])  # every mode of one focal track
    res = score_store(broken, av2_gt, "av2")
    m, counts = res["metrics"], res["non_finite_tracks"]
    assert m["n"] == 19 and m["min_fde_k6"] == np.inf and m["miss_k6"] == 1 / 19
    assert counts["min_fde_k6"] == counts["min_ade_k1"] == counts["brier_min_fde_k6"] == 1
    assert counts["miss_k6"] == 0  # a miss, a finite value
    sid, tid = str(store.scenario_ids[focal[4]]), str(store.track_ids[focal[4]])
    assert res["non_finite_predictions"] == {"tracks": 1, "first": [[sid, tid]]}
    assert "NaN" not in dumps_strict(res) and "Infinity" not in dumps_strict(res)

    # a NaN in the least probable mode only: it never wins, no metric is infinite
    low = int(np.argmin(store.probs[focal[4]]))
    quiet = score_store(_with_nan(store, focal[4], modes=low), av2_gt, "av2")
    assert quiet["metrics"]["min_fde_k6"] == 0.0 and not any(quiet["non_finite_tracks"].values())
    assert quiet["non_finite_predictions"]["tracks"] == 1

    scored = np.flatnonzero(store.categories == TrackCategory.SCORED)[0]
    worlds = score_store(_with_nan(store, scored), av2_gt, "av2_multi", k=(6,))
    assert worlds["non_finite_tracks"]["avg_min_fde_k6"] == 1
    assert worlds["metrics"]["avg_min_fde_k6"] == np.inf
    assert worlds["non_finite_predictions"]["first"] == [[str(store.scenario_ids[scored]),
                                                          str(store.track_ids[scored])]]


def test_score_summary_is_strict_and_names_the_broken_tracks(av2_gt):
    store = oracle_store(av2_gt)
    focal = np.flatnonzero(store.categories == TrackCategory.FOCAL)
    res = score_store(_with_nan(store, focal[0], step=-1), av2_gt, "av2", k=(6,))
    text = score_summary(res)
    head, note = text.rsplit("\n", 1)
    top = json.loads(head, parse_constant=_refuse)
    assert top["protocol"] == "av2" and top["min_fde_k6"] is None and top["n"] == 19
    sid, tid = store.scenario_ids[focal[0]], store.track_ids[focal[0]]
    infinite = ", ".join(f"{k} 1" for k in res["non_finite_tracks"]
                         if k not in ("miss_k6", "p_miss_k6"))  # a miss is finite
    assert note == (
        f"note: 1 scored track(s) have non-finite predictions (scenario {sid} track {tid}); by "
        f"the official convention a non-finite mode never wins and a track without a finite kept "
        f"mode gets infinite errors (and a miss); infinite per metric (non_finite_tracks): "
        f"{infinite}; those means are infinite, null in the JSON")
    assert score_summary(score_store(store, av2_gt, "av2")).count("note:") == 0


def _refuse(token: str):
    raise AssertionError(f"non-strict JSON token {token}")


# --- split-level scoring ---------------------------------------------------------------------


def test_score_split_is_exact_about_what_it_scores(av2_root, av2_gt):
    from trajbench.datasets.argoverse2 import Av2Adapter

    adapter, val = Av2Adapter(), str(av2_root / "val")
    store = noisy_store(av2_gt, seed=3)
    full = score_split(store, adapter, av2_root, progress=False)
    assert full["coverage"]["complete"] and full["metrics"] == score_store(
        store, av2_gt, "av2")["metrics"]
    assert full["ground_truth_failures"] == []

    ids = store.scenarios()
    gone = store.select(scenario_ids=ids[2:])
    with pytest.raises(CoverageError) as info:
        score_split(gone, adapter, av2_root, source="S", progress=False)
    assert str(info.value) == (
        f"S does not cover {val}: 2 of the split's 19 scenario(s) have no prediction "
        f"({ids[0]}, {ids[1]}) (--allow-partial scores the scenarios both hold and lists the "
        f"rest)")
    part = score_split(gone, adapter, av2_root, allow_partial=True, progress=False)
    assert part["num_scenarios"] == part["metrics"]["n"] == 17
    assert part["coverage"]["missing_scenarios"] == ids[:2].tolist()
    assert not part["coverage"]["complete"]
    assert "note: partial score (--allow-partial): 17 scenario(s) scored; 2 of the split's 19 " \
           "scenario(s) have no prediction" in score_summary(part)

    extra = PredictionStore.concat([store, _renamed(store.select(scenario_ids=ids[:1]), "zz")])
    with pytest.raises(CoverageError, match=r"1 of its 20 scenario\(s\) are not in the split "
                                            r"\(zz\)"):
        score_split(extra, adapter, av2_root, progress=False)
    assert score_split(extra, adapter, av2_root, allow_partial=True, progress=False)[
        "metrics"] == full["metrics"]

    scored = np.flatnonzero(store.categories == TrackCategory.SCORED)[0]
    no_scored = store.take(np.arange(len(store)) != scored)
    assert score_split(no_scored, adapter, av2_root, progress=False)["coverage"]["complete"]
    with pytest.raises(CoverageError) as info:
        score_split(no_scored, adapter, av2_root, "val", "av2_multi", source="S",
                    progress=False)
    assert str(info.value) == (
        f"S does not cover {val}: 1 scored track(s) have no prediction (scenario "
        f"{store.scenario_ids[scored]} track {store.track_ids[scored]}) (--allow-partial scores "
        f"the scenarios both hold and lists the rest)")

    with pytest.raises(CoverageError, match="holds predictions for split 'val' .*not 'test'"):
        score_split(store, adapter, av2_root, "test", source="S", progress=False)
    with pytest.raises(CoverageError, match=r"none of the 19 scenario\(s\) of S .* is a "
                                            r"scenario of .*test \(1 scenario\(s\)\)"):
        score_split(store, adapter, av2_root, "test", source="S", allow_partial=True,
                    progress=False)


def _renamed(store: PredictionStore, sid: str) -> PredictionStore:
    return PredictionStore(np.full(len(store), sid), store.track_ids, store.categories,
                           store.trajs, store.probs, store.provenance)
