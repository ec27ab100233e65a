"""`generate`: write N synthetic scenarios of one split as AV2 or AV1 files (``data synth``).

Scene ``i`` of ``(seed, split)`` draws everything from ``np.random.default_rng([seed,
split_code, i])``, so its files do not depend on the number of workers or on which other scenes
are generated; the AV1 city maps depend on ``seed`` only. Files are written under a temporary
name and moved into place with ``os.replace``, so an interrupted run never leaves a partial file
under a final name; a re-run skips scenes whose files all exist. Two runs must not write into
the same folder at the same time.

Speed: each worker takes chunks of up to 32 scenes and draws them in lockstep
(`motion.run_many`: their road-user simulations run as one batch); workers write their files
themselves and return a count. Neither changes a single byte of the output.
"""

from __future__ import annotations

import gc
import os
import time
import uuid
import zlib
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from trajbench.datasets.synthetic import av1_writer, av2_writer, motion
from trajbench.datasets.synthetic.network import IdSource
from trajbench.datasets.synthetic.roads import build_network
from trajbench.datasets.synthetic.scenes import SceneSpec, SynthScene, make_scene_steps

FORMATS = ("av2", "av1")
SPLIT_CODES = {"train": 0, "val": 1, "test": 2}
AV2_SPEC = SceneSpec(num_steps=110, obs_steps=50, min_track_steps=10, bikes=True)
AV1_SPEC = SceneSpec(num_steps=50, obs_steps=20, dt_jitter=0.003, min_track_steps=3, bikes=False)
TEST_STEPS = {"av2": 50, "av1": 20}


@dataclass(frozen=True)
class SynthReport:
    """What `generate` did: scenes newly written / already present, wall time, AV1 map files."""

    format: str
    split: str
    out_dir: Path
    scenes_written: int
    scenes_skipped: int
    seconds: float
    map_files: tuple[Path, ...] = field(default=())


def split_code(split: str) -> int:
    """Stable integer code of a split name (train 0, val 1, test 2, others from a CRC32)."""
    return SPLIT_CODES.get(split, 3 + zlib.crc32(split.encode("utf-8")))


def scene_rng(seed: int, split: str, index: int) -> np.random.Generator:
    return np.random.default_rng([seed, split_code(split), index])


def atomic_write(path: Path, data: bytes) -> None:
    """Write `data` to a hidden temporary file beside `path`, then rename it onto `path`."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
    os.replace(tmp, path)


def _remove_stale_temps(folder: Path) -> None:
    if folder.is_dir():
        for entry in os.scandir(folder):
            if entry.name.startswith(".") and entry.name.endswith(".tmp"):
                os.remove(entry.path)


def av2_scenario_id(rng: np.random.Generator) -> str:
    """A UUID4-formatted scenario id drawn from `rng`."""
    return str(uuid.UUID(bytes=rng.bytes(16), version=4))


Av2Draw = tuple[SynthScene, str, int, tuple[float, float, float]]


def draw_av2_scene(rng: np.random.Generator) -> Av2Draw:
    """One AV2 scene on a fresh network placed in a random city: (scene, city, start ns, ground)."""
    return motion.run(draw_av2_scene_steps(rng))


def draw_av2_scene_steps(rng: np.random.Generator) -> motion.Steps[Av2Draw]:
    """`draw_av2_scene` as `motion.Steps` (its simulations can run with other scenes')."""
    city = str(rng.choice(av2_writer.CITIES))
    (xa, xb), (ya, yb) = av2_writer.CITY_AREAS[city]
    while True:
        ids = IdSource(rng, int(rng.integers(200_000_000, 420_000_000)))
        net = build_network(rng, ids, bikes=AV2_SPEC.bikes)
        offset = np.array([rng.uniform(xa, xb), rng.uniform(ya, yb)])
        net = net.transformed(float(rng.uniform(-np.pi, np.pi)), offset)
        scene = yield from make_scene_steps(rng, net, AV2_SPEC)
        if scene is not None:
            break
    start_ns = int(rng.integers(315_960_000, 316_000_000)) * 1_000_000_000
    start_ns += int(rng.integers(0, 1_000_000_000))
    ground = (
        float(rng.uniform(-20.0, 40.0)),
        float(rng.normal(0, 0.01)),
        float(rng.normal(0, 0.01)),
    )
    return scene, city, start_ns, ground


def _av2_scene(seed: int, split: str, index: int, split_dir: Path) -> motion.Steps[bool]:
    """Write scene `index` unless its files exist (then False): as `motion.Steps`."""
    rng = scene_rng(seed, split, index)
    sid = av2_scenario_id(rng)
    folder = split_dir / sid
    pq_path = folder / f"scenario_{sid}.parquet"
    map_path = folder / f"log_map_archive_{sid}.json"
    if pq_path.is_file() and map_path.is_file():
        return False
    scene, city, start_ns, ground = yield from draw_av2_scene_steps(rng)
    if split == "test":
        scene = scene.truncated(TEST_STEPS["av2"])
    folder.mkdir(parents=True, exist_ok=True)
    _remove_stale_temps(folder)
    atomic_write(map_path, av2_writer.map_json_bytes(av2_writer.map_archive(scene.network, ground)))
    table = av2_writer.scenario_table(scene, sid, city, start_ns)
    atomic_write(pq_path, av2_writer.parquet_bytes(table))
    return True


def draw_av1_scene(seed: int, rng: np.random.Generator) -> tuple[SynthScene, str, float]:
    """One AV1 sequence on a random tile of a random city map: (scene, city, start seconds)."""
    return motion.run(draw_av1_scene_steps(seed, rng))


def draw_av1_scene_steps(
    seed: int, rng: np.random.Generator
) -> motion.Steps[tuple[SynthScene, str, float]]:
    """`draw_av1_scene` as `motion.Steps`."""
    city = "PIT" if rng.random() < 0.55 else "MIA"
    nets = av1_writer.city_tiles(seed, city)
    while True:
        net = nets[int(rng.integers(len(nets)))]
        scene = yield from make_scene_steps(rng, net, AV1_SPEC)
        if scene is not None:
            break
    start = float(rng.integers(315_960_000, 315_990_000)) + float(rng.random())
    return scene, city, start


def _av1_scene(seed: int, split: str, index: int, data_dir: Path) -> motion.Steps[bool]:
    """Write sequence `index` unless its file exists (then False): as `motion.Steps`."""
    path = data_dir / f"{index + 1}.csv"
    if path.is_file():
        return False
    rng = scene_rng(seed, split, index)
    scene, city, start = yield from draw_av1_scene_steps(seed, rng)
    if split == "test":
        scene = scene.truncated(TEST_STEPS["av1"])
    atomic_write(path, av1_writer.csv_text(scene, city, start).encode("utf-8"))
    return True


def write_av1_maps(map_dir: Path, seed: int) -> tuple[Path, ...]:
    """Write both AV1 city maps into `map_dir` (files already there with the same content are
    left alone; a file with other content raises `FileExistsError`)."""
    map_dir.mkdir(parents=True, exist_ok=True)
    _remove_stale_temps(map_dir)
    paths = []
    for city in av1_writer.CITY_IDS:
        for name, data in av1_writer.city_map_files(seed, city).items():
            path = map_dir / name
            if path.is_file():
                if path.read_bytes() != data:
                    raise FileExistsError(
                        f"{path} exists with different content (written with another seed?); "
                        "remove the map_files folder or use the seed it was made with"
                    )
            else:
                atomic_write(path, data)
            paths.append(path)
    return tuple(paths)


def _run_chunk(fmt: str, seed: int, split: str, indices: list[int], folder: str) -> int:
    """Write the scenes `indices` (their simulations run together); how many were written."""
    job = _av2_scene if fmt == "av2" else _av1_scene
    return sum(motion.run_many([job(seed, split, i, Path(folder)) for i in indices]))


def _worker_init() -> None:
    """Pool worker start: exempt the inherited objects from garbage collection (see `generate`)."""
    gc.freeze()


def _chunks(n: int, size: int) -> Iterator[list[int]]:
    for a in range(0, n, size):
        yield list(range(a, min(n, a + size)))


def generate(
    fmt: str,
    out: Path,
    num_scenes: int,
    seed: int = 0,
    split: str = "train",
    workers: int = 1,
    progress: bool = True,
) -> SynthReport:
    """Write `num_scenes` scenarios of `split` under `out` in format `fmt` ("av2" or "av1").

    Layouts: av2 ``out/<split>/<scenario_id>/{scenario_<id>.parquet, log_map_archive_<id>.json}``;
    av1 ``out/<split>/data/<seq_id>.csv`` (ids 1..N) plus the shared ``out/map_files/``.
    """
    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}; expected one of {FORMATS}")
    if num_scenes < 0:
        raise ValueError("num_scenes must be >= 0")
    t0 = time.perf_counter()
    out = Path(out)
    map_files: tuple[Path, ...] = ()
    if fmt == "av1":
        map_files = write_av1_maps(out / "map_files", seed)
        folder = out / split / "data"
        folder.mkdir(parents=True, exist_ok=True)
        _remove_stale_temps(folder)
    else:
        folder = out / split
        folder.mkdir(parents=True, exist_ok=True)
    workers = max(1, int(workers))
    size = max(1, min(32, num_scenes // (workers * 8) or 1))
    # A scene allocates thousands of small containers (map points, lanes), so full garbage
    # collections run every few scenes, and each one walks every object of the process (about
    # 130,000 once trajbench is imported): 8 % of the run time before the other speedups, more
    # after. Freezing the objects that exist before the run leaves the collector only the
    # generator's own (no output changes); workers freeze what they inherit.
    frozen = gc.get_freeze_count() == 0
    if frozen:
        gc.freeze()
    try:
        written = _run_all(fmt, seed, split, num_scenes, folder, workers, size, progress)
    finally:
        if frozen:
            gc.unfreeze()
    return SynthReport(
        format=fmt,
        split=split,
        out_dir=out,
        scenes_written=written,
        scenes_skipped=num_scenes - written,
        seconds=time.perf_counter() - t0,
        map_files=map_files,
    )


def _run_all(
    fmt: str,
    seed: int,
    split: str,
    num_scenes: int,
    folder: Path,
    workers: int,
    size: int,
    progress: bool,
) -> int:
    """Generate every scene (in this process or in `workers` processes); scenes written."""
    written = 0
    with tqdm(total=num_scenes, disable=not progress, unit="scene", desc=f"{fmt} {split}") as bar:
        if workers == 1:
            for chunk in _chunks(num_scenes, size):
                written += _run_chunk(fmt, seed, split, chunk, str(folder))
                bar.update(len(chunk))
        else:
            with ProcessPoolExecutor(max_workers=workers, initializer=_worker_init) as pool:
                futures = [
                    (len(c), pool.submit(_run_chunk, fmt, seed, split, c, str(folder)))
                    for c in _chunks(num_scenes, size)
                ]
                for n, fut in futures:
                    written += fut.result()
                    bar.update(n)
    return written
