"""The prediction store: validation, canonical order, Parquet round trip, from_batch, subsets."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

import trajbench.evaluation.store as predictions
from trajbench.evaluation.store import PredictionStore, Provenance, StoreError, match_rows, row_keys
from trajbench.scene import TrackCategory

K, T = 3, 5


def _prov(**kw) -> Provenance:
    base = dict(dataset="av1", split="val", predictor="toy", run_id="r1", config_hash="abc",
                created="2025-01-01T00:00:00+00:00", extra={"seed": 1})
    return Provenance(**{**base, **kw})


def _store(seed: int = 0, **prov) -> PredictionStore:
    rng = np.random.default_rng(seed)
    sids = np.array(["20", "10", "20", "10", "30", "20"])
    tids = np.array(["a", "a", "b", "c", "a", "c"])
    cats = np.array([3, 3, 2, 1, 3, 0], dtype=np.int8)
    trajs = rng.normal(size=(6, K, T, 2)) * 1000.0 + 4.0e3  # city-like magnitudes
    probs = rng.dirichlet(np.ones(K), 6)
    return PredictionStore(sids, tids, cats, trajs, probs, _prov(**prov))


def test_canonical_order_groups_scenarios_and_keeps_track_order():
    st = _store()
    assert st.scenario_ids.tolist() == ["10", "10", "20", "20", "20", "30"]
    assert st.track_ids.tolist() == ["a", "c", "a", "b", "c", "a"]  # given order inside
    assert st.categories.tolist() == [3, 1, 3, 2, 0, 3]
    assert st.scenarios().tolist() == ["10", "20", "30"]
    assert len(st) == 6 and st.num_modes == K and st.num_steps == T


def test_validation_errors():
    st = _store()
    args = (st.scenario_ids, st.track_ids, st.categories, st.trajs, st.probs, st.provenance)
    with pytest.raises(ValueError, match="duplicate"):
        PredictionStore(np.array(["1", "1"]), np.array(["a", "a"]), st.categories[:2],
                        st.trajs[:2], st.probs[:2], st.provenance)
    with pytest.raises(ValueError, match="float64"):
        PredictionStore(*args[:3], st.trajs.astype(np.float32), *args[4:])
    with pytest.raises(ValueError, match="int8"):
        PredictionStore(*args[:2], st.categories.astype(np.int64), *args[3:])
    with pytest.raises(ValueError, match=r"\[R"):
        PredictionStore(*args[:3], st.trajs[:, :, :, :1], *args[4:])
    bad = st.probs.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        PredictionStore(*args[:4], bad, args[5])
    cats = st.categories.copy()
    cats[0] = 7
    with pytest.raises(ValueError, match="0..3"):
        PredictionStore(*args[:2], cats, *args[3:])
    with pytest.raises(ValueError, match="JSON"):
        _prov(extra={"x": object()})


def test_provenance_round_trip():
    p = _prov(extra={"members": [{"a": 1}]})
    assert Provenance.from_dict(json.loads(json.dumps(p.to_dict()))) == p
    with pytest.raises(ValueError, match="predictor"):
        Provenance.from_dict({"dataset": "av1", "split": "val"})
    assert Provenance("av2", "val", "x").created  # defaults to now


def test_round_trip_is_bit_exact(tmp_path):
    st = _store()
    st.trajs[1, 2, 3] = [np.nan, np.inf]  # broken predictions survive the trip
    path = st.write(tmp_path / "sub" / "preds.parquet", coordinates="float64")
    back = PredictionStore.read(path)
    assert back.provenance == st.provenance
    for name in ("scenario_ids", "track_ids", "categories"):
        np.testing.assert_array_equal(getattr(back, name), getattr(st, name))
    assert back.trajs.dtype == np.float64 and back.categories.dtype == np.int8
    assert back.trajs.tobytes() == st.trajs.tobytes()  # bit-exact, NaN payloads included
    assert back.probs.tobytes() == st.probs.tobytes()
    assert not back.trajs.flags.owndata  # a view of the Arrow buffer, not a per-row copy
    meta = json.loads(pq.read_metadata(path).metadata[b"trajbench"])
    assert (meta["version"], meta["K"], meta["T"], meta["coordinates"]) == (
        predictions.VERSION, K, T, "float64")
    assert pq.read_schema(path).field("trajs").type == pa.list_(pa.float64(), K * T * 2)
    assert [p.name for p in path.parent.iterdir()] == ["preds.parquet"]  # no temp file left


def test_float32_round_trip_rounds_coordinates_once(tmp_path):
    st = _store()
    st.trajs[1, 2, 3] = [np.nan, np.inf]
    back = PredictionStore.read(st.write(tmp_path / "preds.parquet"))  # the default: float32
    assert back.trajs.dtype == np.float64
    np.testing.assert_array_equal(back.trajs, st.trajs.astype(np.float32).astype(np.float64))
    assert back.probs.tobytes() == st.probs.tobytes()  # probabilities stay float64
    finite = np.isfinite(st.trajs)
    # half a float32 ulp at city magnitudes (|x| < 8192 m here): 2^-11 m
    assert np.abs(back.trajs[finite] - st.trajs[finite]).max() <= 2.0 ** -11
    assert pq.read_schema(tmp_path / "preds.parquet").field("trajs").type == pa.list_(
        pa.float32(), K * T * 2)
    again = PredictionStore.read(back.write(tmp_path / "again.parquet"))
    assert again.trajs.tobytes() == back.trajs.tobytes()  # float32 values survive unchanged


def test_empty_store_round_trip(tmp_path):
    st = _store().select(scenario_ids=[])
    assert len(st) == 0
    back = PredictionStore.read(st.write(tmp_path / "empty.parquet"))
    assert len(back) == 0 and back.trajs.shape == (0, K, T, 2)


def test_failed_write_leaves_old_file_and_no_temp(tmp_path, monkeypatch):
    path = tmp_path / "preds.parquet"
    _store(seed=0).write(path)
    before = path.read_bytes()

    def broken(self, table, **kw):
        raise OSError("disk full")

    monkeypatch.setattr(pq.ParquetWriter, "write_table", broken)
    with pytest.raises(OSError, match="disk full"):
        _store(seed=1).write(path)
    with pytest.raises(OSError, match="disk full"):
        _store(seed=1).write(tmp_path / "new.parquet")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["preds.parquet"]
    assert path.read_bytes() == before


def test_read_errors_name_the_file(tmp_path):
    pq.write_table(pa.table({"x": [1, 2]}), tmp_path / "other.parquet")
    with pytest.raises(StoreError, match=r"other\.parquet: not a trajbench prediction store"):
        PredictionStore.read(tmp_path / "other.parquet")

    good = _store().write(tmp_path / "good.parquet")
    data = good.read_bytes()
    (tmp_path / "cut.parquet").write_bytes(data[: len(data) // 2])
    with pytest.raises(StoreError, match=r"cut\.parquet: not a readable Parquet file"):
        PredictionStore.read(tmp_path / "cut.parquet")
    (tmp_path / "text.parquet").write_text("hello")
    with pytest.raises(StoreError, match="text.parquet"):
        PredictionStore.read(tmp_path / "text.parquet")

    table = pq.read_table(good)
    meta = json.loads(pq.read_metadata(good).metadata[b"trajbench"])
    pq.write_table(table.replace_schema_metadata(
        {b"trajbench": json.dumps({**meta, "version": 99}).encode()}), tmp_path / "v99.parquet")
    with pytest.raises(StoreError, match=r"v99\.parquet: .*version 99"):
        PredictionStore.read(tmp_path / "v99.parquet")
    pq.write_table(table.replace_schema_metadata(
        {b"trajbench": json.dumps({**meta, "K": K + 1}).encode()}), tmp_path / "bad.parquet")
    with pytest.raises(StoreError, match=r"bad\.parquet: corrupt prediction store"):
        PredictionStore.read(tmp_path / "bad.parquet")
    with pytest.raises(FileNotFoundError):
        PredictionStore.read(tmp_path / "absent.parquet")


def _hand_batch():
    """Two scenes, 4 slots: scene 0 has 3 real agents, scene 1 has 2; padding has category 0."""
    b, a = 2, 4
    mask = np.array([[1, 1, 1, 0], [1, 1, 0, 0]], dtype=bool)
    cats = np.array([[3, 2, 1, 0], [3, 1, 0, 0]], dtype=np.int8)
    code = (np.arange(b)[:, None] * 10 + np.arange(a)[None, :]).astype(np.float64)  # 10 b + a
    trajs = np.broadcast_to(code[:, :, None, None, None], (b, a, K, T, 2)).copy()
    trajs[..., 1] += np.arange(T)  # a little structure in y
    probs = np.broadcast_to(np.array([0.5, 0.3, 0.2]), (b, a, K)).copy()
    metas = [{"scenario_id": "s9", "agent_ids": ["f9", "x", "y"]},
             {"scenario_id": "s1", "agent_ids": ["f1", "z"]}]
    return trajs, probs, mask, cats, metas


def test_from_batch_rows_line_up_and_skip_padding():
    trajs, probs, mask, cats, metas = _hand_batch()
    st = PredictionStore.from_batch(torch.from_numpy(trajs), torch.from_numpy(probs).float(),
                                    torch.from_numpy(mask), torch.from_numpy(cats), metas,
                                    _prov())
    assert len(st) == 5
    assert st.scenario_ids.tolist() == ["s1", "s1", "s9", "s9", "s9"]
    assert st.track_ids.tolist() == ["f1", "z", "f9", "x", "y"]
    assert st.categories.tolist() == [3, 1, 3, 2, 1]
    # each row's trajectory is the one of its slot (code 10 b + a)
    assert st.trajs[:, 0, 0, 0].tolist() == [10.0, 11.0, 0.0, 1.0, 2.0]
    assert st.trajs.dtype == np.float64 and st.probs.dtype == np.float64
    np.testing.assert_allclose(st.probs.sum(1), 1.0, rtol=1e-6)
    assert not np.isin(st.trajs[:, 0, 0, 0], [3.0, 12.0, 13.0]).any()  # padded slots

    scored = PredictionStore.from_batch(trajs, probs, mask, cats, metas, _prov(), only="scored")
    assert scored.track_ids.tolist() == ["f1", "f9", "x"]
    focal = PredictionStore.from_batch(trajs, probs, mask, cats, metas, _prov(), only="focal")
    assert focal.track_ids.tolist() == ["f1", "f9"]
    assert focal.track_ids.tolist() == st.focal().track_ids.tolist()


def test_from_batch_refuses_misaligned_ids():
    trajs, probs, mask, cats, metas = _hand_batch()
    metas[1] = {"scenario_id": "s1", "agent_ids": ["f1"]}
    with pytest.raises(ValueError, match="1 agent ids for 2 real agent slots"):
        PredictionStore.from_batch(trajs, probs, mask, cats, metas, _prov())
    with pytest.raises(ValueError, match="only"):
        PredictionStore.from_batch(trajs, probs, mask, cats, metas, _prov(), only="some")


def test_select_concat_and_padded():
    st = _store()
    a = st.select(scenario_ids=["10", "30"])
    b = st.select(scenario_ids=["20"])
    assert a.scenarios().tolist() == ["10", "30"] and len(b) == 3
    assert st.select(categories=[TrackCategory.FOCAL]).track_ids.tolist() == ["a", "a", "a"]
    both = PredictionStore.concat([b, a])
    assert both.keys().tolist() == st.keys().tolist()
    assert both.trajs.tobytes() == st.trajs.tobytes()
    assert both.provenance == st.provenance
    with pytest.raises(ValueError, match="duplicate"):
        PredictionStore.concat([st, a])
    with pytest.raises(ValueError, match="av1/val and av1/train"):
        PredictionStore.concat([a, _store(split="train").select(scenario_ids=["20"])])
    other = PredictionStore.concat([a, _store(run_id="r2").select(scenario_ids=["20"])])
    assert len(other.provenance.extra["concat_of"]) == 2

    pad = st.padded(["30", "20"])
    assert pad.trajs.shape == (2, 3, K, T, 2)
    assert pad.mask.tolist() == [[True, False, False], [True, True, True]]
    assert pad.track_ids.tolist() == [["a", "", ""], ["a", "b", "c"]]
    assert pad.categories.tolist() == [[3, -1, -1], [3, 2, 0]]
    np.testing.assert_array_equal(pad.trajs[1, 2], st.trajs[4])
    assert pad.trajs[0, 1:].max() == 0.0
    np.testing.assert_array_equal(pad.rows[pad.mask], [5, 2, 3, 4])
    with pytest.raises(KeyError, match="not in the store"):
        st.padded(["20", "99"])
    assert st.padded().scenario_ids.tolist() == ["10", "20", "30"]


def test_match_rows():
    keys = row_keys(np.array(["1", "1", "2"]), np.array(["a", "b", "a"]))
    wanted = row_keys(np.array(["2", "3", "1"]), np.array(["a", "a", "b"]))
    assert match_rows(keys, wanted).tolist() == [2, -1, 1]
    assert match_rows(keys[:0], wanted).tolist() == [-1, -1, -1]


def test_match_pairs_codes_are_consistent():
    have = (np.array(["1", "1", "2"]), np.array(["a", "b", "a"]))
    wanted = (np.array(["2", "3", "1", "1"]), np.array(["a", "a", "b", "c"]))
    assert predictions.match_pairs(have, wanted).tolist() == [2, -1, 1, -1]
    a, b = predictions.pair_codes(have, (have[0][::-1], have[1][::-1]))
    assert a.tolist() == b[::-1].tolist() and len(set(a.tolist())) == 3


def _with_probs(store: PredictionStore, probs: np.ndarray) -> pa.Table:
    """The store's Arrow table with its probabilities replaced (no validation)."""
    table = store.to_arrow("float64")
    col = pa.FixedSizeListArray.from_arrays(pa.array(probs.reshape(-1)), store.num_modes)
    return table.set_column(table.schema.get_field_index("probs"), "probs", col)


def test_bad_probabilities_name_the_first_row_and_can_be_read_as_broken(tmp_path):
    st = _store()
    probs = st.probs.copy()
    probs[2, 1], probs[4, 0] = np.inf, np.nan  # rows (20, a) and (20, c)
    with pytest.raises(ValueError) as info:
        PredictionStore(st.scenario_ids, st.track_ids, st.categories, st.trajs, probs,
                        st.provenance)
    want = np.round(probs[2], 6).tolist()
    assert str(info.value) == (f"probs must be finite and >= 0: 2 row(s) are not, e.g. "
                               f"scenario 20, track a: {want}")
    path = tmp_path / "inf.parquet"
    pq.write_table(_with_probs(st, probs), path)
    with pytest.raises(StoreError, match=r"inf\.parquet: corrupt prediction store \(probs must "
                                         r"be finite and >= 0: 2 row\(s\) are not, e\.g\. "
                                         r"scenario 20, track a"):
        PredictionStore.read(path)
    broken = PredictionStore.read(path, non_finite_probs="broken")
    assert broken.provenance.extra["non_finite_probs_rows"] == 2
    assert np.isnan(broken.trajs[[2, 4]]).all() and (broken.probs[[2, 4]] == 0).all()
    keep = [0, 1, 3, 5]
    np.testing.assert_array_equal(broken.trajs[keep], st.trajs[keep])
    np.testing.assert_array_equal(broken.probs[keep], st.probs[keep])
    assert PredictionStore.read(path.parent / "inf.parquet", "broken").keys().tolist() == \
        st.keys().tolist()
    with pytest.raises(ValueError, match="non_finite_probs"):
        PredictionStore.read(path, non_finite_probs="drop")
