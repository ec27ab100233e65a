"""Streaming store files: row groups of whole scenarios, scenario cursors, version 1 files."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import trajbench.evaluation.store_files as store_files
from trajbench.evaluation.store import PredictionStore, Provenance, StoreError
from trajbench.evaluation.store_files import StoreReader, StoreWriter

K, T = 2, 3


def _store(scenarios: int = 7, seed: int = 0) -> PredictionStore:
    """`scenarios` scenarios "s00".."s06" with 1-3 tracks each (focal first)."""
    rng = np.random.default_rng(seed)
    sids, tids, cats = [], [], []
    for s in range(scenarios):
        n = 1 + s % 3
        sids += [f"s{s:02d}"] * n
        tids += ["focal"] + [f"t{j}" for j in range(1, n)]
        cats += [3] + [2] * (n - 1)
    r = len(sids)
    return PredictionStore(np.array(sids), np.array(tids), np.array(cats, dtype=np.int8),
                           rng.normal(size=(r, K, T, 2)) * 100 + 3000,
                           rng.dirichlet(np.ones(K), r),
                           Provenance("av2", "val", "toy", created="2026-01-01T00:00:00+00:00"))


def _equal(a: PredictionStore, b: PredictionStore) -> None:
    for name in ("scenario_ids", "track_ids", "categories", "trajs", "probs"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def _parts(store: PredictionStore, cuts: list[int]) -> list[PredictionStore]:
    """`store` cut before the scenarios numbered `cuts`."""
    ids = store.scenarios()
    bounds = [0, *cuts, len(ids)]
    pairs = zip(bounds[:-1], bounds[1:], strict=True)
    return [store.select(scenario_ids=ids[a:b]) for a, b in pairs]


def test_writer_makes_row_groups_of_whole_scenarios(tmp_path):
    st = _store()
    path = tmp_path / "p.parquet"
    with StoreWriter(path, st.provenance, K, T, "float64", row_group_scenarios=2) as writer:
        for part in _parts(st, [1, 4]):  # parts of 1, 3 and 3 scenarios
            writer.append(part)
    meta = pq.ParquetFile(path).metadata
    groups = [pq.ParquetFile(path).read_row_group(g).column("scenario_id").to_pylist()
              for g in range(meta.num_row_groups)]
    assert [sorted(set(g)) for g in groups] == [["s00", "s01"], ["s02", "s03"], ["s04", "s05"],
                                                ["s06"]]
    _equal(PredictionStore.read(path), st)
    assert writer.rows_written == len(st) and writer.scenarios_written == 7
    assert [p.name for p in tmp_path.iterdir()] == ["p.parquet"]


def test_writer_refuses_scenarios_out_of_order_and_keeps_the_old_file(tmp_path):
    st = _store()
    path = st.write(tmp_path / "p.parquet")
    before = path.read_bytes()
    first, second = _parts(st, [3])
    with (pytest.raises(ValueError, match=r"p\.parquet: scenario s00 appended after s06"),
          StoreWriter(path, st.provenance, K, T) as writer):
        writer.append(second)
        writer.append(first)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["p.parquet"]
    with (pytest.raises(ValueError, match="ascending scenario order, each scenario once"),
          StoreWriter(tmp_path / "q.parquet", st.provenance, K, T) as writer):
        writer.append(first)
        writer.append(first.select(scenario_ids=["s02"]))
    assert not (tmp_path / "q.parquet").exists()


def test_close_records_the_final_provenance(tmp_path):
    st = _store()
    writer = StoreWriter(tmp_path / "p.parquet", st.provenance, K, T)
    writer.append(st)
    final = Provenance("av2", "val", "toy", extra={"dropped": 3})
    writer.close(final)
    reader = StoreReader(tmp_path / "p.parquet")
    assert reader.provenance == final and reader.coordinates == "float32"
    assert reader.num_rows == len(st) and (reader.num_modes, reader.num_steps) == (K, T)


@pytest.mark.parametrize("batch_rows", [1, 3, 1 << 14])
def test_cursor_chunks_and_through_give_back_every_row_once(tmp_path, monkeypatch, batch_rows):
    monkeypatch.setattr(store_files, "READ_BATCH_ROWS", batch_rows)
    st = _store()
    reader = StoreReader(st.write(tmp_path / "p.parquet", "float64"))
    chunks = list(reader.chunks(3))
    assert [c.scenarios().tolist() for c in chunks] == [["s00", "s01", "s02"],
                                                        ["s03", "s04", "s05"], ["s06"]]
    _equal(PredictionStore.concat(chunks), st)
    for cursor in (reader.cursor(), st.cursor()):  # a file and a store in memory walk alike
        assert cursor.through("s01").scenarios().tolist() == ["s00", "s01"]
        assert len(cursor.through("s01")) == 0  # nothing is given twice
        assert cursor.through("s03x").scenarios().tolist() == ["s02", "s03"]  # ids between
        assert cursor.next_chunk(2).scenarios().tolist() == ["s04", "s05"]
        rest = cursor.rest()
        assert rest.scenarios().tolist() == ["s06"] and len(rest) == 1
        assert cursor.next_chunk(2) is None and len(cursor.rest()) == 0
    np.testing.assert_array_equal(reader.scenarios(), st.scenarios())


def test_version_1_files_still_read(tmp_path):
    """A version-1 file (float64 trajectories, metadata in the schema, one write)."""
    st = _store()
    table = st.to_arrow("float64")
    meta = json.loads(table.schema.metadata[b"trajbench"])
    meta["version"] = 1
    del meta["coordinates"]
    path = tmp_path / "v1.parquet"
    pq.write_table(table.replace_schema_metadata({b"trajbench": json.dumps(meta).encode()}), path)
    reader = StoreReader(path)
    assert reader.coordinates == "float64" and reader.meta["version"] == 1
    _equal(PredictionStore.read(path), st)
    _equal(PredictionStore.concat(list(reader.chunks(2))), st)


def test_an_unsorted_file_reads_whole_but_not_in_chunks(tmp_path, monkeypatch):
    monkeypatch.setattr(store_files, "READ_BATCH_ROWS", 4)
    st = _store()
    table = st.to_arrow("float64")
    path = tmp_path / "shuffled.parquet"
    blocks = [np.flatnonzero(st.scenario_ids == s) for s in st.scenarios()[::-1]]
    pq.write_table(table.take(pa.array(np.concatenate(blocks))), path)  # scenarios reversed
    _equal(PredictionStore.read(path), st)  # canonical order on construction
    with pytest.raises(StoreError, match=r"shuffled\.parquet: rows are not sorted by scenario"):
        list(StoreReader(path).chunks(2))


def test_reader_messages_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"absent\.parquet: prediction store not found"):
        StoreReader(tmp_path / "absent.parquet")
    pq.write_table(pa.table({"x": [1]}), tmp_path / "other.parquet")
    with pytest.raises(StoreError, match=r"other\.parquet: not a trajbench prediction store"):
        StoreReader(tmp_path / "other.parquet")
    with pytest.raises(ValueError, match="coordinates must be one of"):
        StoreWriter(tmp_path / "x.parquet", _store().provenance, K, T, "float16")
