"""K-means ensembles of prediction stores (alignment, refusals, chunking)."""

from __future__ import annotations

import numpy as np
import pytest
from stores import K, noisy_store, oracle_store

from trajbench.evaluation.ensemble_stores import ensemble_stores
from trajbench.evaluation.scoring import score_store
from trajbench.evaluation.store import PredictionStore, Provenance
from trajbench.scene import TrackCategory


def test_ensemble_of_two_copies_gives_the_modes_back(av2_gt):
    store = noisy_store(av2_gt, seed=1, scale=10.0)
    copy = PredictionStore(store.scenario_ids, store.track_ids, store.categories,
                           store.trajs.copy(), store.probs.copy(),
                           Provenance("av2", "val", "noisy1", run_id="again"))
    ens = ensemble_stores([store, copy], k=K)
    assert ens.keys().tolist() == store.keys().tolist()
    np.testing.assert_allclose(ens.probs.sum(1), 1.0, atol=1e-12)
    order = np.argsort(-store.probs, axis=1, kind="stable")
    want = np.take_along_axis(store.trajs, order[..., None, None], 1)
    np.testing.assert_allclose(ens.trajs, want, atol=1e-9)
    np.testing.assert_allclose(ens.probs, np.take_along_axis(store.probs, order, 1), atol=1e-12)
    assert ens.provenance.predictor == "ensemble"
    assert [m["run_id"] for m in ens.provenance.extra["members"]] == ["1", "again"]

    worlds = ensemble_stores([store, copy], multi_world=True)
    np.testing.assert_allclose(worlds.probs.sum(1), 1.0, atol=1e-12)
    rows = np.flatnonzero(store.scenario_ids == store.scenarios()[0])
    focal = rows[store.categories[rows] == TrackCategory.FOCAL][0]
    order = np.argsort(-store.probs[focal], kind="stable")
    np.testing.assert_allclose(worlds.trajs[rows], store.trajs[rows][:, order], atol=1e-9)
    np.testing.assert_array_equal(worlds.probs[rows], worlds.probs[rows[:1]].repeat(len(rows), 0))
    assert score_store(worlds, av2_gt, "av2_multi")["metrics"]["avg_min_fde_k6"] == \
        pytest.approx(score_store(store, av2_gt, "av2_multi")["metrics"]["avg_min_fde_k6"])


def test_ensemble_aligns_row_order_and_refuses_mismatches(av2_gt):
    a = noisy_store(av2_gt, seed=1)
    b = noisy_store(av2_gt, seed=2)
    perm = np.random.default_rng(0).permutation(len(b))
    shuffled = b.take(perm)  # same rows, other order inside the scenarios
    e1, e2 = ensemble_stores([a, b]), ensemble_stores([a, shuffled])
    assert e1.trajs.tobytes() == e2.trajs.tobytes()

    with pytest.raises(ValueError, match="different splits"):
        ensemble_stores([a, PredictionStore(b.scenario_ids, b.track_ids, b.categories, b.trajs,
                                            b.probs, Provenance("av2", "train", "x"))])
    with pytest.raises(ValueError, match="other scenarios"):
        ensemble_stores([a, b.select(scenario_ids=b.scenarios()[1:])])
    with pytest.raises(ValueError, match=r"other \(scenario, track\) rows"):
        ensemble_stores([a, b.focal()])
    with pytest.raises(ValueError, match=r"\[K, T, 2\]"):
        ensemble_stores([a, _fewer_modes(b)])


def _fewer_modes(store: PredictionStore) -> PredictionStore:
    probs = store.probs[:, :3] / store.probs[:, :3].sum(1, keepdims=True)
    return PredictionStore(store.scenario_ids, store.track_ids, store.categories,
                           store.trajs[:, :3].copy(), probs, store.provenance)


def test_chunking_changes_no_result(av2_gt, monkeypatch):
    import trajbench.evaluation.ensemble_stores as store_ensemble

    a, b = noisy_store(av2_gt, seed=1), noisy_store(av2_gt, seed=2)
    worlds = ensemble_stores([a, b], multi_world=True)
    tracks = ensemble_stores([a, b])
    monkeypatch.setattr(store_ensemble, "WORLD_CHUNK", 4)
    monkeypatch.setattr(store_ensemble, "ENSEMBLE_CHUNK_ROWS", 7)
    assert ensemble_stores([a, b], multi_world=True).trajs.tobytes() == worlds.trajs.tobytes()
    assert ensemble_stores([a, b]).trajs.tobytes() == tracks.trajs.tobytes()


def test_oracle_and_ensemble_on_synthetic(synth_gt):
    """The same checks without the shared samples (synthetic AV1: the focal track is scored)."""
    gt = synth_gt[0].select("focal")
    oracle = oracle_store(gt, dataset="synthetic")
    for protocol, key in (("av1", "min_fde_k6"), ("av2", "min_fde_k1"),
                          ("av2_multi", "avg_min_fde_k6")):
        res = score_store(oracle, gt, protocol)
        assert res["metrics"][key] == 0.0 and res["num_scenarios"] == 6, protocol
    twice = ensemble_stores([oracle, oracle])
    order = np.argsort(-oracle.probs, axis=1, kind="stable")
    np.testing.assert_allclose(twice.trajs, np.take_along_axis(
        oracle.trajs, order[..., None, None], 1), atol=1e-9)
    np.testing.assert_allclose(twice.probs.sum(1), 1.0, atol=1e-12)
    assert score_store(twice, gt, "av1")["metrics"]["min_fde_k6"] == pytest.approx(0, abs=1e-9)


def _nan_row(store: PredictionStore, row: int, step: int = 10) -> PredictionStore:
    trajs = store.trajs.copy()
    trajs[row, :, step] = np.nan  # not the endpoint: k-means on endpoints would not notice
    return PredictionStore(store.scenario_ids, store.track_ids, store.categories, trajs,
                           store.probs, store.provenance)


def test_non_finite_members_are_refused_or_dropped(av2_gt):
    a, b = noisy_store(av2_gt, seed=1), noisy_store(av2_gt, seed=2)
    row = 7
    bad = _nan_row(b, row)
    sid, tid = a.scenario_ids[row], a.track_ids[row]
    with pytest.raises(ValueError) as info:
        ensemble_stores([a, bad], names=["A", "B"])
    assert str(info.value) == (
        f"B: scenario {sid}, track {tid}: non-finite trajectory (mode 0, step 10) (1 track(s) "
        f"of this store); refusing to ensemble it (--drop-non-finite / drop_non_finite=True "
        f"leaves such candidates out)")

    both, dropped = ensemble_stores([a, b]), ensemble_stores([a, bad], drop_non_finite=True)
    assert np.isfinite(dropped.trajs).all()
    others = np.arange(len(a)) != row
    assert dropped.trajs[others].tobytes() == both.trajs[others].tobytes()
    alone = ensemble_stores([a.take([row]), a.take([row])])  # = a's own modes, sorted
    np.testing.assert_allclose(dropped.trajs[row], alone.trajs[0], atol=1e-9)
    np.testing.assert_allclose(dropped.probs[row], alone.probs[0], atol=1e-12)
    assert dropped.provenance.extra["dropped_non_finite"] == {
        "candidates": 1, "modes": K, "tracks": 1, "scenarios": 1, "by_member": [0, 1]}
    assert "dropped_non_finite" not in both.provenance.extra

    worlds = ensemble_stores([a, bad], multi_world=True, drop_non_finite=True)
    rows = np.flatnonzero(a.scenario_ids == sid)
    info_w = worlds.provenance.extra["dropped_non_finite"]
    assert info_w["candidates"] == info_w["tracks"] == len(rows) and info_w["scenarios"] == 1
    solo = ensemble_stores([a.take(rows), a.take(rows)], multi_world=True)
    np.testing.assert_allclose(worlds.trajs[rows], solo.trajs, atol=1e-9)
    rest = ~np.isin(a.scenario_ids, [sid])
    full = ensemble_stores([a, b], multi_world=True)
    assert worlds.trajs[rest].tobytes() == full.trajs[rest].tobytes()

    with pytest.raises(ValueError, match=f"scenario {sid}, track {tid}: every store's "
                                         f"prediction is non-finite"):
        ensemble_stores([_nan_row(a, row), bad], drop_non_finite=True)


def test_ensemble_shows_progress_over_tracks_and_scenarios(av2_gt, capsys):
    a, b = noisy_store(av2_gt, seed=1, scale=10.0), noisy_store(av2_gt, seed=2, scale=10.0)
    quiet = ensemble_stores([a, b], k=K)
    assert capsys.readouterr().err == ""  # no bar unless asked for
    shown = ensemble_stores([a, b], k=K, progress=True)
    err = capsys.readouterr().err
    assert "ensemble: 100%" in err and f"{len(a)}/{len(a)} [" in err and "tracks" in err, err
    np.testing.assert_array_equal(shown.trajs, quiet.trajs)  # the bar changes nothing
    ensemble_stores([a, b], multi_world=True, progress=True)
    scenarios = len(np.unique(a.scenario_ids))
    err = capsys.readouterr().err
    assert f"{scenarios}/{scenarios} [" in err and "scenarios" in err, err


@pytest.mark.parametrize("multi_world", [False, True])
def test_five_store_files_in_small_chunks_equal_one_chunk(av2_gt, tmp_path, multi_world):
    """The streamed ensemble (4 of 19 scenarios at a time) is exactly the whole one."""
    from trajbench.evaluation.ensemble_stores import ensemble_files
    from trajbench.evaluation.store_files import StoreReader

    stores = [noisy_store(av2_gt, seed=s) for s in range(5)]
    stores[2].trajs[5, 1, 7] = np.nan  # one broken candidate: dropped in its chunk
    paths = [st.write(tmp_path / f"m{i}.parquet", "float64") for i, st in enumerate(stores)]
    whole = ensemble_stores([PredictionStore.read(p) for p in paths], multi_world=multi_world,
                            drop_non_finite=True)
    out, prov, rows = ensemble_files([StoreReader(p) for p in paths], tmp_path / "ens.parquet",
                                     multi_world=multi_world, drop_non_finite=True,
                                     chunk_scenarios=4, coordinates="float64")
    streamed = PredictionStore.read(out)
    assert rows == len(whole) == len(streamed)
    for name in ("scenario_ids", "track_ids", "categories"):
        np.testing.assert_array_equal(getattr(streamed, name), getattr(whole, name))
    assert streamed.trajs.tobytes() == whole.trajs.tobytes()  # exactly, not within a tolerance
    assert streamed.probs.tobytes() == whole.probs.tobytes()
    assert prov.extra["dropped_non_finite"] == whole.provenance.extra["dropped_non_finite"]
    broken_scenario = stores[2].scenario_ids == stores[2].scenario_ids[5]
    assert prov.extra["dropped_non_finite"]["candidates"] == (
        int(broken_scenario.sum()) if multi_world else 1)  # a world drops its whole scenario
    assert streamed.provenance == prov and prov.config_hash == whole.provenance.config_hash
    one, _, _ = ensemble_files([StoreReader(p) for p in paths], tmp_path / "one.parquet",
                               multi_world=multi_world, drop_non_finite=True,
                               chunk_scenarios=10**6, coordinates="float64")
    assert PredictionStore.read(one).trajs.tobytes() == streamed.trajs.tobytes()


def test_streamed_ensemble_refuses_members_of_other_scenarios(av2_gt, tmp_path):
    from trajbench.evaluation.ensemble_stores import ensemble_files
    from trajbench.evaluation.store_files import StoreReader

    a, b = noisy_store(av2_gt, seed=1), noisy_store(av2_gt, seed=2)
    pa_, pb = a.write(tmp_path / "a.parquet"), b.focal().write(tmp_path / "b.parquet")
    with pytest.raises(ValueError, match=r"other \(scenario, track\) rows"):
        ensemble_files([StoreReader(pa_), StoreReader(pb)], tmp_path / "e.parquet",
                       chunk_scenarios=4)
    pc = b.select(scenario_ids=b.scenarios()[1:]).write(tmp_path / "c.parquet")
    with pytest.raises(ValueError, match=r"c\.parquet covers other scenarios than .*a\.parquet"):
        ensemble_files([StoreReader(pa_), StoreReader(pc)], tmp_path / "e.parquet",
                       names=[str(pa_), str(pc)])
    assert not (tmp_path / "e.parquet").exists()
