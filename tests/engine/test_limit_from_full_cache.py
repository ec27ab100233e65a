"""``--limit N`` reads the first N scenarios of the split's full feature cache when one exists
(`prepare_split(..., reuse_full_cache=True)`, `find_complete_cache`), instead of building a
second cache of the first N files; without an up-to-date full cache it builds one as before."""

from __future__ import annotations

import multiprocessing
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from trajbench.data.batch import SceneDataset
from trajbench.data.preprocess import _locate_scenes, find_complete_cache, preprocess
from trajbench.datasets.synthetic_source import SyntheticAdapter, SyntheticConfig
from trajbench.engine.data import prepare_split
from trajbench.locks import hold_cache

ADAPTER = SyntheticAdapter(SyntheticConfig(map_radius=20))


@pytest.fixture
def root(synth_root: Path, tmp_path: Path) -> Path:
    """A private copy of the six synthetic AV1-format val scenes (the tests edit files)."""
    dest = tmp_path / "raw"
    shutil.copytree(synth_root, dest)
    return dest


def _files(root: Path) -> list[Path]:
    return [Path(f) for f in ADAPTER.scenario_files(root, "val")]


def _prepare(root: Path, cache: Path, limit: int | None, reuse: bool = True):
    return prepare_split(ADAPTER, "synthetic", root, "val", cache, limit=limit, progress=False,
                         reuse_full_cache=reuse)


def _folders(cache: Path) -> list[Path]:
    return sorted(p for p in cache.iterdir() if p.is_dir())


def _snapshot(cache: Path) -> dict[str, int]:
    """Every file below `cache` (but the lock files) with its modification time."""
    return {str(p.relative_to(cache)): p.stat().st_mtime_ns for p in cache.rglob("*")
            if p.is_file() and p.name != ".lock"}


def _ids(dataset: SceneDataset) -> list[str]:
    return [dataset[i][0]["scenario_id"] for i in range(len(dataset))]


def _same_samples(a: SceneDataset, b: SceneDataset) -> None:
    assert len(a) == len(b)
    for i in range(len(a)):
        (meta_a, arrays_a), (meta_b, arrays_b) = a[i], b[i]
        assert meta_a == meta_b
        assert list(arrays_a) == list(arrays_b)
        for key in arrays_a:
            np.testing.assert_array_equal(arrays_a[key], arrays_b[key], err_msg=key)


def _bump_mtime(path: Path) -> None:
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))


def test_limit_reads_the_first_scenes_of_the_full_cache(root, tmp_path, capsys):
    cache = tmp_path / "cache"
    full = _prepare(root, cache, None)
    assert full.indices is None and len(full.dataset()) == 6
    before = _snapshot(cache)
    capsys.readouterr()

    limited = _prepare(root, cache, 3)
    out = capsys.readouterr().out
    assert limited.cache_dir == full.cache_dir and limited.indices == [0, 1, 2]
    assert _folders(cache) == [full.cache_dir]  # no second cache
    assert _snapshot(cache) == before  # nothing written
    assert f"using the first 3 of 6 scenarios of the full cache {full.cache_dir}" in out
    report = limited.report
    assert (report.total, report.succeeded, report.failed, report.written_shards) == (3, 3, 0, 0)
    dataset = limited.dataset()
    assert len(dataset) == 3
    assert _ids(dataset) == [ADAPTER.scenario_id(f) for f in _files(root)[:3]]

    # exactly what the cache of the first three files alone serves, augmentation included
    alone = _prepare(root, tmp_path / "alone", 3, reuse=False)
    assert alone.cache_dir.name != full.cache_dir.name and alone.indices is None
    _same_samples(dataset, alone.dataset())
    _same_samples(limited.dataset(mirror_mode="fixed", mirror_prob=0.5, seed=1),
                  alone.dataset(mirror_mode="fixed", mirror_prob=0.5, seed=1))

    # a limit at or past the split's size is the whole cache
    whole = _prepare(root, cache, 50)
    assert whole.cache_dir == full.cache_dir and whole.indices is None
    assert _folders(cache) == [full.cache_dir]


def test_skipped_scenes_are_mapped_by_file(root, tmp_path, capsys):
    files = _files(root)
    files[1].write_text("not,an,argoverse\ncsv,file,at all\n")
    cache = tmp_path / "cache"
    full = _prepare(root, cache, None)
    assert full.report.failed == 1
    capsys.readouterr()

    limited = _prepare(root, cache, 3)
    out = capsys.readouterr().out
    assert limited.cache_dir == full.cache_dir and limited.indices == [0, 1]
    assert "using the first 3 of 6 scenarios of the full cache" in out
    assert "(2 cached, 1 skipped by preprocessing)" in out
    assert _ids(limited.dataset()) == [ADAPTER.scenario_id(f) for f in (files[0], files[2])]
    alone = _prepare(root, tmp_path / "alone", 3, reuse=False)
    assert limited.report.failures == alone.report.failures
    assert (limited.report.total, limited.report.succeeded) == (3, 2)
    _same_samples(limited.dataset(), alone.dataset())

    first = _prepare(root, cache, 1)  # the skipped file is the one past the limit
    assert first.indices == [0] and first.report.failed == 0


def test_first_n_over_several_shards(root, tmp_path):
    files = _files(root)
    files[2].write_text("garbage\n")
    cache = tmp_path / "cache"
    preprocess(ADAPTER, root, "val", cache, shard_size=2, progress=False)
    found = find_complete_cache(ADAPTER, root, "val", cache, shard_size=2)
    assert found is not None and sorted(found.shards) == [0, 1, 2]
    for n in range(1, 8):
        subset = found.first(n)
        assert subset is not None
        kept = [f for f in files[:n] if f != files[2]]
        assert subset.indices == list(range(len(kept))), n
        assert len(subset.failures) == (n > 2) and subset.total == min(n, 6)
        ids = _ids(SceneDataset(found.cache_dir, indices=subset.indices))
        assert ids == [ADAPTER.scenario_id(f) for f in kept]

    # a change past the first files: their shards still serve them, the whole cache is stale
    _bump_mtime(files[5])
    assert find_complete_cache(ADAPTER, root, "val", cache, shard_size=2) is None
    partial = find_complete_cache(ADAPTER, root, "val", cache, shard_size=2, check_first=3)
    assert partial is not None and sorted(partial.shards) == [0, 1]
    assert partial.first(4) is not None and partial.first(5) is None
    # another shard size, limits or feature config is another cache
    assert find_complete_cache(ADAPTER, root, "val", cache) is None
    assert find_complete_cache(ADAPTER, root, "val", cache, shard_size=2, max_agents=10) is None


def test_scenes_are_located_by_the_failures_when_their_sources_differ():
    chunk = ["a", "b", "c", "d"]
    fails = [{"source": "b", "reason": "bad"}]
    meta = {"scenes": [{"source": None}, {"source": "x"}, {"source": "y"}], "failures": fails}
    assert _locate_scenes(meta, chunk) == ([0, 2, 3], [(1, fails[0])])
    meta = {"scenes": [{"source": "a"}, {"source": "c"}, {"source": "d"}],
            "failures": [{"source": "map.json", "reason": "bad map"}]}
    assert _locate_scenes(meta, chunk) == ([0, 2, 3], [(1, meta["failures"][0])])
    meta = {"scenes": [{"source": "x"}, {"source": "y"}, {"source": "z"}],
            "failures": [{"source": "map.json", "reason": "bad map"}]}
    assert _locate_scenes(meta, chunk) is None
    assert _locate_scenes({"scenes": [], "failures": []}, chunk) is None


def test_a_changed_input_falls_back_to_a_cache_of_its_own(root, tmp_path, capsys):
    files = _files(root)
    cache = tmp_path / "cache"
    full = _prepare(root, cache, None)
    _bump_mtime(files[1])
    capsys.readouterr()

    limited = _prepare(root, cache, 3)
    assert "using the first" not in capsys.readouterr().out
    alone = _prepare(root, tmp_path / "alone", 3, reuse=False)
    assert limited.cache_dir.name == alone.cache_dir.name != full.cache_dir.name
    assert limited.indices is None and limited.report.written_shards == 1
    assert _folders(cache) == sorted([full.cache_dir, limited.cache_dir])

    # once the full cache is brought up to date it serves the limit again
    again = _prepare(root, cache, None)
    assert again.cache_dir == full.cache_dir and again.report.changed == [str(files[1])]
    reused = _prepare(root, cache, 3)
    assert reused.cache_dir == full.cache_dir and reused.indices == [0, 1, 2]


def test_without_a_full_cache_the_limit_builds_its_own(root, tmp_path, capsys):
    cache = tmp_path / "cache"
    limited = _prepare(root, cache, 3)
    assert "using the first" not in capsys.readouterr().out
    assert limited.indices is None and limited.report.total == 3
    assert _folders(cache) == [limited.cache_dir] and len(limited.dataset()) == 3
    assert limited.cache_dir.name == _prepare(root, tmp_path / "other", 3,
                                              reuse=False).cache_dir.name

    # an unfinished full cache (no index.json) is not used either
    full = _prepare(root, cache, None)
    (full.cache_dir / "index.json").unlink()
    assert find_complete_cache(ADAPTER, root, "val", cache) is None
    assert _prepare(root, cache, 3).cache_dir == limited.cache_dir
    # nor is a full cache without the flag
    full = _prepare(root, cache, None)
    assert _prepare(root, cache, 3, reuse=False).cache_dir == limited.cache_dir


def _hold(cache_dir: str, held, release) -> None:
    with hold_cache(cache_dir):
        held.set()
        release.wait(30)


def test_a_cache_being_written_is_not_used(root, tmp_path):
    cache = tmp_path / "cache"
    full = _prepare(root, cache, None)
    ctx = multiprocessing.get_context("fork")
    held, release = ctx.Event(), ctx.Event()
    writer = ctx.Process(target=_hold, args=(str(full.cache_dir), held, release))
    writer.start()
    try:
        assert held.wait(30)
        assert find_complete_cache(ADAPTER, root, "val", cache) is None
    finally:
        release.set()
        writer.join(30)
    assert find_complete_cache(ADAPTER, root, "val", cache) is not None


def test_scene_dataset_subset(root, tmp_path):
    full = _prepare(root, tmp_path / "cache", None)
    every = SceneDataset(full.cache_dir)
    subset = SceneDataset(full.cache_dir, indices=[4, 1])
    assert len(subset) == 2
    assert _ids(subset) == [_ids(every)[4], _ids(every)[1]]
    assert subset[(3, 0)][0]["scenario_id"] == _ids(every)[4]
    assert subset.cache_index(1) == 1 and subset.cache_index(0) == 4
    assert subset.meta(0) == every.meta(4) == every.cache.meta(4)
    for bad in (2, -1):
        with pytest.raises(IndexError):
            subset[bad]
    with pytest.raises(IndexError, match="out of range"):
        SceneDataset(full.cache_dir, indices=[0, 6])
    # the augmentation draw is keyed on the position in the subset
    mirrored = SceneDataset(full.cache_dir, mirror_mode="fixed", mirror_prob=0.5, seed=2,
                            indices=[5, 4, 3, 2, 1, 0])
    draws = [bool(np.random.default_rng([2, 0, i]).random() < 0.5) for i in range(6)]
    assert [mirrored[i][0]["mirrored"] for i in range(6)] == draws
    assert len(set(draws)) == 2
