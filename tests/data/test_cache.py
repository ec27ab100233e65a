"""The shard codec (``trajbench-cache/2``): every array reads back bit for bit, shards are small.

Real scenes (the AV2 samples of every split, AV1 samples without a map), synthetic AV1- and
AV2-format scenes and adversarial arrays (NaN payloads, -0.0, inf, empty and 0-d arrays, int64
extremes, bool, float16/float64) go through `write_shard` and come back from `ShardReader.read`
with the same keys in the same order, dtypes, shapes and bytes; floats are compared through their
unsigned-integer views so that -0.0 and NaN payloads count. Dataset items from a preprocessed
cache equal `build_features` of the scene; two writes give identical bytes; a real AV2 scene
costs at most 43,000 bytes of shard file; an old (``trajbench-cache/1``) shard is refused with
one line that says what to do.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import zstandard

from trajbench.data.batch import SceneDataset
from trajbench.data.cache import (
    FORMAT,
    FeatureCache,
    ShardReader,
    read_shard_metadata,
    save_safetensors,
    shard_path,
    stored_bytes_per_key,
    write_shard,
)
from trajbench.data.preprocess import preprocess
from trajbench.datasets.argoverse1 import Av1Adapter
from trajbench.datasets.argoverse2 import Av2Adapter
from trajbench.datasets.synthetic_source import SyntheticAdapter
from trajbench.features.builder import build_features, build_primitives

#: the issue-15 budget: shard bytes per real AV2 scene
MAX_BYTES_PER_AV2_SCENE = 43_000
AV2_SPLITS = ("val", "test", "fixture-variant")
_UINTS = {1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}

Scene = tuple[dict, dict[str, np.ndarray]]


def bits(a: np.ndarray) -> np.ndarray:
    """The unsigned-integer view of `a` (native byte order), so that comparing sees every bit."""
    a = np.asarray(a)
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("="))
    return a.view(np.uint8 if a.dtype == np.bool_ else _UINTS[a.itemsize])


def assert_bit_identical(got: dict[str, np.ndarray], expected: dict[str, np.ndarray],
                         fresh: bool = True) -> None:
    """Same keys in the same order, dtypes, shapes and bits; `fresh`: every array of `got` is
    also writable and C-contiguous (as `ShardReader.read` returns them)."""
    assert list(got) == list(expected)  # same keys, same order
    for key, want in expected.items():
        want = np.asarray(want)
        have = got[key]
        assert isinstance(have, np.ndarray), key
        assert have.dtype == want.dtype.newbyteorder("="), key
        assert have.shape == want.shape, key
        assert np.array_equal(bits(have), bits(want)), key
        assert have.tobytes() == np.ascontiguousarray(bits(want)).tobytes(), key
        assert not fresh or (have.flags.writeable and have.flags.c_contiguous), key


def round_trip(scenes: list[Scene], path: Path, failures: list | None = None) -> ShardReader:
    """Write `scenes` into one shard at `path`, read every scene back and compare."""
    files = [str(meta.get("source", i)) for i, (meta, _) in enumerate(scenes)]
    write_shard(path, files, scenes, failures or [])
    reader = ShardReader(path)
    assert len(reader) == len(scenes)
    for i, (meta, arrays) in enumerate(scenes):
        assert reader.metas[i] == json.loads(json.dumps(meta))
        assert_bit_identical(reader.read(i), arrays)
    return reader


def _av2_files(av2_root: Path) -> list[tuple[Path, str]]:
    found = []
    for split in AV2_SPLITS:
        if (av2_root / split).is_dir():
            found += [(p, split) for p in Av2Adapter().scenario_files(av2_root, split)]
    return found


@pytest.fixture(scope="module")
def av2_scenes(av2_root) -> list[Scene]:
    """`build_primitives` of every real AV2 sample (val, test, fixture-variant)."""
    adapter = Av2Adapter()
    feats = [build_primitives(adapter.load(p, "test" if split == "test" else "val"))
             for p, split in _av2_files(av2_root)]
    return [(f.meta, f.arrays) for f in feats]


@pytest.fixture(scope="module")
def synth_av2_root(tmp_path_factory) -> Path:
    """Three synthetic AV2-format val scenes (seed 5)."""
    from trajbench.datasets.synthetic import generate

    root = tmp_path_factory.mktemp("synth-av2") / "raw"
    generate("av2", root, 3, seed=5, split="val", progress=False)
    return root


def _synthetic_scenes(root: Path) -> list[Scene]:
    adapter = SyntheticAdapter()
    feats = [build_primitives(adapter.load(p, "val")) for p in adapter.scenario_files(root, "val")]
    return [(f.meta, f.arrays) for f in feats]


# --- bit-exact round trips ------------------------------------------------------------------


def test_real_av2_scenes_round_trip_bit_for_bit(av2_scenes, tmp_path):
    assert len(av2_scenes) >= 19
    assert {m["split"] for m, _ in av2_scenes} >= {"val", "test"}
    reader = round_trip(av2_scenes, tmp_path / "all.safetensors")
    layouts = {tuple((k, str(a.dtype), a.ndim) for k, a in arrays.items())
               for _, arrays in av2_scenes}
    assert len(reader.schemas) == len(layouts)  # one per distinct (keys, dtypes, ranks)
    first = av2_scenes[0][1]
    assert list(reader.read(0)) == list(first)  # build_primitives' key order
    for k in range(0, len(av2_scenes), 4):  # shards of 4 as preprocess writes them
        round_trip(av2_scenes[k : k + 4], tmp_path / f"four-{k}.safetensors")


def test_synthetic_av1_and_av2_scenes_round_trip(synth_root, synth_av2_root, tmp_path):
    av1, av2 = _synthetic_scenes(synth_root), _synthetic_scenes(synth_av2_root)
    assert {m["layout"] for m, _ in av1} == {"av1"} and {m["layout"] for m, _ in av2} == {"av2"}
    round_trip(av1, tmp_path / "av1.safetensors")
    round_trip(av2, tmp_path / "av2.safetensors")
    round_trip(av1 + av2, tmp_path / "mixed.safetensors")  # two layouts, two schemas


def test_real_av1_scenes_without_map_round_trip(shared_data, tmp_path):
    csvs = sorted((shared_data / "av1" / "sample" / "data").glob("*.csv"))[:3]
    if not csvs:
        pytest.skip(f"AV1 sample CSVs not found under {shared_data / 'av1'}")
    feats = [build_primitives(Av1Adapter().load(p, "val")) for p in csvs]
    scenes = [(f.meta, f.arrays) for f in feats]
    assert any(0 in a.shape for _, arrays in scenes for a in arrays.values())  # no map: empty
    round_trip(scenes, tmp_path / "av1.safetensors")


def _nan_payloads(dtype, n: int, seed: int) -> np.ndarray:
    """`n` NaNs of `dtype` with random payloads and both signs."""
    uint = _UINTS[np.dtype(dtype).itemsize]
    nbits = 8 * np.dtype(dtype).itemsize
    mant = {16: 10, 32: 23, 64: 52}[nbits]
    rng = np.random.default_rng(seed)
    exp = np.array(((1 << (nbits - 1 - mant)) - 1) << mant, dtype=uint)
    payload = rng.integers(1, 1 << mant, size=n, dtype=np.uint64).astype(uint)
    sign = (rng.integers(0, 2, size=n).astype(uint) << uint(nbits - 1)).astype(uint)
    return (exp | payload | sign).view(dtype)


def _adversarial() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(15)
    i64 = np.iinfo(np.int64)
    special = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1e-45, -3.4e38, 5e-324],
                       dtype=np.float64)
    out: dict[str, np.ndarray] = {
        "scene/origin": np.array([3841.262279150001, -0.0]),
        "scene/rot": np.array([[-0.0, -1.0], [1.0, np.nan]]),
        "f32/nan_payloads": _nan_payloads(np.float32, 600, 1).reshape(30, 10, 2),
        "f64/nan_payloads": _nan_payloads(np.float64, 300, 2).reshape(3, 100),
        "f16/nan_payloads": _nan_payloads(np.float16, 20, 3).reshape(4, 5),
        "f32/specials": np.tile(special.astype(np.float32), (40, 3, 1)),
        "f64/specials": special.reshape(2, 4),
        "f32/random_bits": rng.integers(0, 2**32, size=(7, 333), dtype=np.uint32)
                              .view(np.float32),  # every kind of float, NaNs included
        "f64/random_bits": rng.integers(0, 2**63, size=(5, 60, 3), dtype=np.uint64)
                              .view(np.float64),
        "f64/vector": np.array([-0.0, np.inf, -np.nan, 1.5]),
        "i64/extremes": np.array([[i64.min, i64.max], [i64.max, i64.min], [0, -1], [1, i64.min]]),
        "i64/random": rng.integers(i64.min, i64.max, size=700, dtype=np.int64),
        "i32/extremes": np.array([2**31 - 1, -(2**31), 0, -1, 2**31 - 1], dtype=np.int32),
        "i32/sorted_edges": np.sort(rng.integers(0, 5000, size=(900, 2), dtype=np.int32), 0),
        "i16/grid": rng.integers(-(2**15), 2**15, size=(3, 4, 5), dtype=np.int16),
        "i8/codes": np.array([-128, 127, 0, -1], dtype=np.int8),
        "u8/attrs": rng.integers(0, 256, size=(300, 12), dtype=np.uint8),
        "bool/mask": rng.random((50, 110)) < 0.5,
        "bool/0d": np.array(True),
        "f32/0d": np.array(-0.0, dtype=np.float32),
        "f64/0d_nan": _nan_payloads(np.float64, 1, 4).reshape(()),
        "i64/0d": np.array(i64.min),
        "i32/0d": np.array(-7, dtype=np.int32),
        "u8/0d": np.array(255, dtype=np.uint8),
        "f32/empty_rows": np.zeros((0, 110, 2), dtype=np.float32),
        "f32/empty_middle": np.zeros((3, 0, 2), dtype=np.float32),
        "f32/empty_last": np.zeros((4, 2, 0), dtype=np.float32),
        "f64/empty": np.zeros(0),
        "i32/empty_edges": np.zeros((0, 2), dtype=np.int32),
        "i64/empty_middle": np.zeros((2, 0), dtype=np.int64),
        "bool/empty": np.zeros((0, 110), dtype=bool),
        "u8/empty": np.zeros((0, 12), dtype=np.uint8),
        "f32/one_column": rng.standard_normal((9, 1)).astype(np.float32),
        "f32/transposed": rng.standard_normal((6, 40)).astype(np.float32).T,  # not contiguous
        "f32/big_endian": np.arange(24, dtype=">f4").reshape(4, 6) - 7.25,
        "i32/big_endian": np.arange(-5, 5, dtype=">i4"),
    }
    return out


def test_adversarial_arrays_round_trip_bit_for_bit(tmp_path):
    arrays = _adversarial()
    round_trip([({"name": "adversarial"}, arrays)], tmp_path / "one.safetensors")
    # other scenes of the same shard: the same schema with other shapes, and other schemas
    # (a key missing, a key added, a dtype and a rank changed): each scene keeps its own
    same = {k: v[:1] if v.ndim and len(v) > 1 else v for k, v in arrays.items()}
    fewer = {k: v for k, v in list(arrays.items())[::-1][:5]}
    changed = dict(arrays, **{"i32/extremes": arrays["i32/extremes"].astype(np.int64),
                              "f64/vector": arrays["f64/vector"][:, None], "extra": np.ones(3)})
    scenes = [({"i": 0}, arrays), ({"i": 1}, same), ({"i": 2}, fewer), ({"i": 3}, changed),
              ({"i": 4}, {}), ({"i": 5}, arrays)]
    reader = round_trip(scenes, tmp_path / "mixed.safetensors")
    assert len(reader.schemas) == 4  # arrays and same share one; fewer, changed and {} differ


def test_unsupported_dtypes_are_refused(tmp_path):
    for bad in (np.array(["a"]), np.array([1 + 2j]), np.array([1], dtype=np.uint32)):
        with pytest.raises(TypeError, match="cannot be stored"):
            write_shard(tmp_path / "s.safetensors", [], [({}, {"x": bad})], [])


def test_two_writes_give_identical_bytes(av2_scenes, synth_root, tmp_path):
    scenes = av2_scenes[:4] + _synthetic_scenes(synth_root)[:2] + [({}, _adversarial())]
    failures = [{"source": "x.parquet", "reason": "unreadable parquet"}]
    write_shard(tmp_path / "a.safetensors", ["f1", "f2"], scenes, failures)
    write_shard(tmp_path / "b.safetensors", ["f1", "f2"], scenes, failures)
    assert (tmp_path / "a.safetensors").read_bytes() == (tmp_path / "b.safetensors").read_bytes()


def test_shards_are_plain_safetensors_files(av2_scenes, tmp_path):
    from safetensors import safe_open
    from safetensors.numpy import load_file

    for name, scenes in (("full", av2_scenes[:3]), ("empty", [])):
        path = tmp_path / f"{name}.safetensors"
        write_shard(path, ["f"], scenes, [{"source": "f", "reason": "r"}] if not scenes else [])
        standard, ours = load_file(str(path)), ShardReader(path)
        assert standard.keys() == ours._tensors.keys() == {
            "scenes/blob", "scenes/offsets", "scenes/meta"}
        assert all(np.array_equal(standard[k], ours._tensors[k]) for k in standard)
        with safe_open(str(path), "np") as f:
            assert f.metadata()["format"] == FORMAT
        assert len(ours) == len(scenes) == len(standard["scenes/offsets"]) - 1


def test_read_shard_metadata(av2_scenes, tmp_path):
    path = tmp_path / "s.safetensors"
    failures = [{"source": "bad.parquet", "reason": "unreadable parquet"}]
    files = [m["source"] for m, _ in av2_scenes[:3]] + ["bad.parquet"]
    write_shard(path, files, av2_scenes[:3], failures)
    meta = read_shard_metadata(path)
    assert meta == {"files": files, "scenes": [m for m, _ in av2_scenes[:3]],
                    "failures": failures, "stamps": None}  # written without file stamps
    stamps = ["10:1", "11:2", "12:3", "missing"]
    write_shard(path, files, av2_scenes[:3], failures, stamps)
    assert read_shard_metadata(path)["stamps"] == stamps
    assert read_shard_metadata(tmp_path / "missing.safetensors") is None
    data = path.read_bytes()
    for cut in (4, 200, len(data) - 10):  # partial files
        (tmp_path / "cut.safetensors").write_bytes(data[:cut])
        assert read_shard_metadata(tmp_path / "cut.safetensors") is None


def test_a_corrupt_scene_frame_is_detected(av2_scenes, tmp_path):
    path = tmp_path / "s.safetensors"
    write_shard(path, ["f"], av2_scenes[:1], [])
    data = bytearray(path.read_bytes())
    data[-5000] ^= 0x10  # inside the scene's frame (the metadata tensor is smaller)
    path.write_bytes(bytes(data))
    with pytest.raises((ValueError, zstandard.ZstdError)):
        ShardReader(path).read(0)


# --- caches made by preprocess --------------------------------------------------------------


@pytest.fixture(scope="module")
def av2_val_cache(av2_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cache")
    report = preprocess(Av2Adapter(), av2_root, "val", out, shard_size=4, progress=False)
    assert report.succeeded == 19 and report.failed == 0
    return report.cache_dir


def test_dataset_items_equal_build_features(av2_root, av2_val_cache):
    dataset = SceneDataset(av2_val_cache)
    files = Av2Adapter().scenario_files(av2_root, "val")
    assert len(dataset) == len(files) == 19
    for i, path in enumerate(files):
        expected = build_features(Av2Adapter().load(path, "val"))
        meta, arrays = dataset[i]
        assert meta == dict(expected.meta, mirrored=False)
        assert_bit_identical(arrays, expected.arrays, fresh=False)  # assembled views


def test_cache_arrays_and_meta_equal_build_primitives(av2_root, av2_val_cache):
    cache = FeatureCache(av2_val_cache)
    for i, path in enumerate(Av2Adapter().scenario_files(av2_root, "val")):
        expected = build_primitives(Av2Adapter().load(path, "val"))
        assert cache.meta(i) == expected.meta
        assert_bit_identical(cache.arrays(i), expected.arrays)


@pytest.mark.parametrize("shard_size", [4, 128])
def test_bytes_per_real_av2_scene(av2_root, tmp_path, shard_size):
    """The whole shard files (header, metadata, frames) over the 19 real val scenes."""
    report = preprocess(Av2Adapter(), av2_root, "val", tmp_path, shard_size=shard_size,
                        progress=False)
    shards = sorted((report.cache_dir / "shards").glob("*.safetensors"))
    assert len(shards) == -(-19 // shard_size)
    per_scene = sum(p.stat().st_size for p in shards) / report.succeeded
    assert per_scene <= MAX_BYTES_PER_AV2_SCENE, f"{per_scene:.0f} bytes per scene"


def test_stored_bytes_per_key(av2_val_cache):
    cache = FeatureCache(av2_val_cache)
    per_key = stored_bytes_per_key(av2_val_cache)
    first = cache.arrays(0)
    assert list(per_key) == list(first)
    for key in per_key:
        raw = np.mean([cache.arrays(i)[key].nbytes for i in range(len(cache))])
        assert per_key[key]["raw"] == pytest.approx(raw)
        assert per_key[key]["compressed"] > 0
    raw_total = sum(v["raw"] for v in per_key.values())
    packed_total = sum(v["compressed"] for v in per_key.values())
    files = sum(p.stat().st_size for p in (av2_val_cache / "shards").glob("*.safetensors"))
    assert packed_total < 0.7 * raw_total
    assert packed_total == pytest.approx(files / len(cache), rel=0.1)


# --- old shards -----------------------------------------------------------------------------


def _write_v1_shard(path: Path, scenes: list[Scene]) -> None:
    """A shard as trajbench-cache/1 wrote it (per-key concatenated arrays, JSON metadata)."""
    tensors = {}
    for key in scenes[0][1]:
        parts = [np.asarray(a[key]) for _, a in scenes]
        parts = [p[None] for p in parts] if key.startswith("scene/") else parts
        tensors[f"a/{key}"] = np.concatenate(parts)
        tensors[f"n/{key}"] = np.array([len(p) for p in parts], dtype=np.int64)
    save_safetensors(tensors, path, {"format": "trajbench-cache/1", "files": json.dumps(["f"]),
                                     "scenes": json.dumps([m for m, _ in scenes]),
                                     "failures": "[]"})


def test_an_old_shard_gives_one_clear_error(av2_scenes, av2_root, tmp_path):
    old = tmp_path / "old.safetensors"
    _write_v1_shard(old, av2_scenes[:2])
    with pytest.raises(ValueError) as exc:
        ShardReader(old)
    message = str(exc.value)
    assert "\n" not in message
    assert str(old) in message and "trajbench-cache/1" in message
    assert "re-run `trajbench preprocess`" in message
    assert read_shard_metadata(old) is None  # preprocess would rewrite it

    # an old cache folder: its first read names the shard
    report = preprocess(Av2Adapter(), av2_root, "val", tmp_path / "c", shard_size=128,
                        limit=2, progress=False)
    _write_v1_shard(shard_path(report.cache_dir, 0), av2_scenes[:2])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cache = FeatureCache(report.cache_dir)
    with pytest.raises(ValueError, match="shard-00000.safetensors: a trajbench-cache/1 shard"):
        cache.arrays(0)
