"""preprocess: bad inputs are counted and skipped; a kill -9 mid-run resumes to the same cache."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from bad_inputs import AV2_CASES, make_av1_corpus, make_av2_corpus

from trajbench.data.batch import SceneDataset
from trajbench.data.cache import FeatureCache
from trajbench.data.preprocess import preprocess
from trajbench.datasets.argoverse1 import Av1Adapter
from trajbench.datasets.argoverse2 import Av2Adapter
from trajbench.datasets.av1_map import MapError
from trajbench.features.builder import build_primitives


def test_bad_av2_inputs_are_reported_and_skipped(av2_root, tmp_path):
    src = Av2Adapter().scenario_files(av2_root, "val")[0].parent
    make_av2_corpus(src, tmp_path / "data")
    report = preprocess(Av2Adapter(), tmp_path / "data", "val", tmp_path / "cache",
                        shard_size=3, progress=False)
    assert report.total == len(AV2_CASES) + 1
    assert report.succeeded == 1 and report.failed == len(AV2_CASES)
    reasons = " | ".join(f["reason"] for f in report.failures)
    for fragment in AV2_CASES.values():
        assert fragment in reasons
    assert all(Path(f["source"]).name.startswith(("scenario_", "log_map_archive_"))
               for f in report.failures)
    cache = FeatureCache(report.cache_dir)
    assert len(cache) == 1 and cache.meta(0)["source"].endswith("scenario_one-lane.parquet")
    assert cache.arrays(0)["lanes/local"].shape[0] >= 1
    assert "failed: 7" in report.summary()
    index = json.loads((report.cache_dir / "index.json").read_text())
    assert index["failed"] == len(AV2_CASES)


def test_bad_av1_csv_is_reported_and_skipped(shared_data, tmp_path):
    csv = sorted((shared_data / "av1" / "sample" / "data").glob("*.csv"))[0]
    make_av1_corpus(csv, tmp_path / "data")
    report = preprocess(Av1Adapter(), tmp_path / "data", "val", tmp_path / "cache",
                        progress=False)
    assert (report.succeeded, report.failed) == (1, 1)
    assert "900001.csv" in report.failures[0]["source"]
    assert "Y" in report.failures[0]["reason"]
    _, arrays = SceneDataset(report.cache_dir)[0]
    assert arrays["agents/history"].shape[1:] == (3, 20)
    assert arrays["lanes/features"].shape == (0, 10, 10)  # no map: every consumer copes


def _replicated_root(av2_root: Path, dest: Path, copies: int) -> Path:
    """``dest/val`` with `copies` symlinked copies of each real val scenario folder."""
    split = dest / "val"
    split.mkdir(parents=True)
    for k in range(copies):
        for folder in sorted((av2_root / "val").iterdir()):
            (split / f"{k:02d}-{folder.name}").symlink_to(folder.resolve())
    return dest


def test_resume_after_kill_9(av2_root, tmp_path):
    root = _replicated_root(av2_root, tmp_path / "data", copies=5)
    out = tmp_path / "cache"
    script = (
        "import sys\n"
        "from trajbench.datasets.argoverse2 import Av2Adapter\n"
        "from trajbench.data.preprocess import preprocess\n"
        f"preprocess(Av2Adapter(), {str(root)!r}, 'val', {str(out)!r}, shard_size=1,"
        " progress=False)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script])
    deadline = time.time() + 120
    shards: list[Path] = []
    while time.time() < deadline and proc.poll() is None:
        shards = list(out.glob("*/shards/shard-*.safetensors"))
        if len(shards) >= 5:
            break
        time.sleep(0.01)
    assert proc.poll() is None, "preprocess finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    cache_dir = next(out.iterdir())
    assert not (cache_dir / "index.json").exists()
    with pytest.raises(FileNotFoundError, match="did not finish"):
        FeatureCache(cache_dir)
    written_before = len(list(cache_dir.glob("shards/shard-*.safetensors")))
    assert 5 <= written_before < 95

    resumed = preprocess(Av2Adapter(), root, "val", out, shard_size=1, progress=False)
    assert resumed.cache_dir == cache_dir
    assert resumed.resumed_shards >= written_before - 1  # the one being renamed may be lost
    assert resumed.resumed_shards + resumed.written_shards == 95
    assert resumed.succeeded == 95 and resumed.failed == 0
    assert not list(cache_dir.glob("shards/.*tmp*"))

    cache = FeatureCache(resumed.cache_dir)
    files = Av2Adapter().scenario_files(root, "val")
    assert len(cache) == len(files) == 95
    for i in (0, written_before - 1, written_before, 94):  # either side of the kill
        expected = build_primitives(Av2Adapter().load(files[i], "val"))
        assert cache.meta(i) == expected.meta
        got = cache.arrays(i)
        assert got.keys() == expected.arrays.keys()
        assert all(np.array_equal(got[k], expected.arrays[k]) for k in got)


def test_parallel_equals_serial(av2_root, tmp_path):
    serial = preprocess(Av2Adapter(), av2_root, "val", tmp_path / "s", shard_size=4,
                        progress=False)
    parallel = preprocess(Av2Adapter(), av2_root, "val", tmp_path / "p", shard_size=4,
                          workers=2, progress=False)
    a, b = FeatureCache(serial.cache_dir), FeatureCache(parallel.cache_dir)
    assert len(a) == len(b) == 19
    for i in range(19):
        xa, xb = a.arrays(i), b.arrays(i)
        assert all(np.array_equal(xa[k], xb[k]) for k in xa)


def test_a_limited_run_never_clobbers_the_full_cache(av2_root, tmp_path):
    full = preprocess(Av2Adapter(), av2_root, "val", tmp_path, shard_size=4, progress=False)
    small = preprocess(Av2Adapter(), av2_root, "val", tmp_path, shard_size=4, limit=3,
                       progress=False)
    assert small.cache_dir != full.cache_dir
    assert len(FeatureCache(full.cache_dir)) == 19 and len(FeatureCache(small.cache_dir)) == 3


def test_a_stale_index_is_detected(av2_root, tmp_path):
    report = preprocess(Av2Adapter(), av2_root, "val", tmp_path, shard_size=4, progress=False)
    index_file = report.cache_dir / "index.json"
    index = json.loads(index_file.read_text())
    index["shards"][0]["scenes"] = 3
    index_file.write_text(json.dumps(index))
    with pytest.raises(ValueError, match="stale"):
        FeatureCache(report.cache_dir).arrays(0)


def test_a_broken_setup_stops_the_run_and_is_retried(shared_data, tmp_path):
    empty_maps = tmp_path / "maps"
    empty_maps.mkdir()
    adapter = Av1Adapter(map_dir=empty_maps)
    with pytest.raises(MapError):
        preprocess(adapter, shared_data / "av1", "forecasting_sample", tmp_path / "cache",
                   progress=False)
    cache_dir = next((tmp_path / "cache").iterdir())
    assert not list(cache_dir.glob("shards/*.safetensors"))  # nothing recorded as "failed"
    assert not (cache_dir / "index.json").exists()
