"""Scoring a store file chunk by chunk gives exactly the metrics of scoring the whole store."""

from __future__ import annotations

import json

import numpy as np
import pytest

from trajbench.datasets.argoverse2 import Av2Adapter
from trajbench.evaluation.results import dumps_strict
from trajbench.evaluation.scoring import CoverageError, score_split, score_store
from trajbench.evaluation.store import PredictionStore, Provenance
from trajbench.evaluation.store_files import StoreReader


def _store(gt, seed: int = 0) -> PredictionStore:
    """Six noisy copies of each scored track's future (city frame), a few broken modes."""
    rng = np.random.default_rng(seed)
    future = np.nan_to_num(gt.future, nan=0.0)
    scale = np.array([0.3, 1.0, 2.0, 3.0, 5.0, 8.0])[:, None, None]  # per mode
    trajs = future[:, None] + rng.normal(size=(len(gt), 6, gt.num_steps, 2)) * scale
    trajs[np.flatnonzero(gt.categories == 3)[6], 2, 10] = np.nan  # a broken focal mode
    probs = rng.dirichlet(np.ones(6), len(gt))
    return PredictionStore(gt.scenario_ids, gt.track_ids, gt.categories, trajs, probs,
                           Provenance("av2", "val", "noisy", created="2026-01-01T00:00:00+00:00"))


def _same(a: dict, b: dict) -> None:
    assert json.loads(dumps_strict(a)) == json.loads(dumps_strict(b))


@pytest.mark.parametrize("protocol", ["av2", "av2_multi"])
def test_streamed_equals_whole(av2_root, av2_gt, tmp_path, protocol):
    store = _store(av2_gt)
    path = store.write(tmp_path / "p.parquet", "float64")
    adapter = Av2Adapter()
    whole = score_store(store, av2_gt, protocol)  # the whole store, the whole ground truth
    one_chunk = score_split(store, adapter, av2_root, protocol=protocol, progress=False)
    streamed = score_split(StoreReader(path), adapter, av2_root, protocol=protocol,
                           progress=False, chunk_scenarios=4)  # 19 scenes: 5 chunks
    assert streamed["num_scenarios"] == 19 and streamed["coverage"]["complete"]
    _same(streamed, one_chunk)
    _same({k: v for k, v in streamed.items() if k in whole}, whole)
    assert streamed["non_finite_predictions"]["tracks"] == 1
    assert streamed["metrics"] == whole["metrics"]  # bit for bit, not within a tolerance


def test_streamed_partial_scores_equal_one_chunk(av2_root, av2_gt, tmp_path):
    store = _store(av2_gt, seed=1)
    ids = store.scenarios()
    focal = store.categories == 3
    # drop two scenarios and one scored (non-focal) track of a third
    drop = np.isin(store.scenario_ids, ids[[2, 11]])
    drop[np.flatnonzero((store.scenario_ids == ids[5]) & ~focal)[:1]] = True
    part = store.take(~drop)
    path = part.write(tmp_path / "p.parquet")
    adapter = Av2Adapter()
    with pytest.raises(CoverageError, match=r"2 of the split's 19 scenario\(s\) have no "
                                            r"prediction"):
        score_split(StoreReader(path), adapter, av2_root, progress=False, chunk_scenarios=3)
    for protocol in ("av2", "av2_multi"):
        one = score_split(PredictionStore.read(path), adapter, av2_root, protocol=protocol,
                          allow_partial=True, progress=False)
        streamed = score_split(path, adapter, av2_root, protocol=protocol, allow_partial=True,
                               progress=False, chunk_scenarios=3)
        _same(streamed, one)
        assert streamed["coverage"]["missing_scenarios"] == ids[[2, 11]].tolist()
    assert one["missing"]["scenarios_dropped"] == [ids[5]]  # av2_multi drops the scenario
    assert one["num_scenarios"] == 16


def test_a_missing_scored_track_is_refused_after_streaming(av2_root, av2_gt, tmp_path):
    store = _store(av2_gt, seed=2)
    last = store.scenarios()[-1]
    drop = (store.scenario_ids == last) & (store.categories == 2)
    path = store.take(~drop).write(tmp_path / "p.parquet")
    with pytest.raises(CoverageError, match=rf"scored track\(s\) have no prediction "
                                            rf"\(scenario {last} track"):
        score_split(path, Av2Adapter(), av2_root, protocol="av2_multi", progress=False,
                    chunk_scenarios=5)
