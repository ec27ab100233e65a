"""Benchmark the data pipeline: both AV2 readers stage by stage, the cache, and worker scaling.

Usage::

    python benchmarks/bench_pipeline.py [--shared ../shared/data] [--repeats 3] [--copies 30]
                                        [--workers 2] [--synthetic 0] [--baseline CHECKOUT]
                                        [--out FILE.md]

Everything is measured in one run, so that the ratios are comparable (absolute times on a shared
machine are not):

* **Stages** on the real AV2 samples (val + test + fixture-variant), ms per scene, both paths
  (each pass in a fresh process, passes alternating):
  ``reader=av2`` (av2's ``load_argoverse_scenario_parquet`` / ``ArgoverseStaticMap.from_json`` /
  ``get_lane_segment_centerline``, the adapter's conversion, shards in the raw v1 layout) and the
  default fast path (`trajbench.datasets.av2_columnar`, compressed v2 shards). The features are
  the same code on both paths. ``--repeats`` timed passes per path, each after a warm-up pass.
* **Cache**: bytes per scene (whole shard files / scenes) of the raw v1 layout (every array
  stored as is, as ``trajbench-cache/1`` did) and of the v2 shards, per key; the time of one
  dataset item (shard read + assemble) from each.
* **Preprocess**: ``trajbench preprocess`` end to end (processes, shards, progress off) on
  ``--copies`` copies of the real val scenes (symbolic links), fast path with 1 and ``--workers``
  workers and the av2 path with 1.
* ``--baseline CHECKOUT``: the same preprocess run by an older checkout (e.g. a ``git
  worktree`` of the revision before the fast reader), in a subprocess, 1 worker.
* **AV1**: the AV1 reader's stages on the real AV1 sample CSVs.
* ``--synthetic N``: the same stage table on N generated AV2 scenes.

The header names the CPU, torch's CPU capability and the revision.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from av2.datasets.motion_forecasting.scenario_serialization import (
    load_argoverse_scenario_parquet,
)
from av2.map.map_api import ArgoverseStaticMap

from trajbench.data.batch import SceneDataset, collate_scenes
from trajbench.data.cache import (
    save_safetensors,
    stored_bytes_per_key,
    write_shard,
)
from trajbench.data.preprocess import preprocess
from trajbench.datasets import av2_columnar
from trajbench.datasets.argoverse2 import (
    Av2Adapter,
    build_scene,
    check_parquet,
    grid_steps,
    scenario_to_scene,
)
from trajbench.features.builder import assemble, build_primitives
from trajbench.features.config import FeatureConfig
from trajbench.precision import cpu_info
from trajbench.revision import git_revision

STAGES = ("parquet", "map", "centerlines", "scene", "features", "write")
PATHS = ("av2", "fast")
STAGE_NOTES = {
    "parquet": "av2: check + load_argoverse_scenario_parquet; fast: read_scenario",
    "map": "av2: ArgoverseStaticMap.from_json; fast: parse_map (orjson, arrays)",
    "centerlines": "av2: get_lane_segment_centerline per lane; fast: lane_centerlines",
    "scene": "tracks onto the grid, map objects, Scene (av2: scenario_to_scene, centerlines "
             "looked up)",
    "features": "build_primitives (the same code on both paths)",
    "write": "one shard of all scenes: v1 raw layout / v2 compressed, per scene",
}


def real_files(root: Path) -> list[tuple[str, Path]]:
    adapter = Av2Adapter()
    return [("test" if split == "test" else "val", path)
            for split in ("val", "test", "fixture-variant")
            for path in adapter.scenario_files(root, split)]


def map_path(path: Path) -> Path:
    return path.with_name(f"log_map_archive_{path.stem.removeprefix('scenario_')}.json")


def av2_stages(split: str, path: Path, config: FeatureConfig) -> tuple[dict[str, float], Any]:
    """Seconds per stage of the av2 path for one scene, and its primitives."""
    t0 = time.perf_counter()
    check_parquet(path)
    scenario = load_argoverse_scenario_parquet(path)
    t1 = time.perf_counter()
    static_map = ArgoverseStaticMap.from_json(map_path(path))
    t2 = time.perf_counter()
    centerlines = {lane_id: static_map.get_lane_segment_centerline(lane_id)
                   for lane_id in static_map.vector_lane_segments}
    t3 = time.perf_counter()
    # the conversion without computing the centerlines a second time: they are looked up
    static_map.get_lane_segment_centerline = centerlines.__getitem__  # type: ignore[method-assign]
    scene = scenario_to_scene(scenario, static_map, split, path)
    t4 = time.perf_counter()
    prims = build_primitives(scene, config)
    t5 = time.perf_counter()
    return {"parquet": t1 - t0, "map": t2 - t1, "centerlines": t3 - t2, "scene": t4 - t3,
            "features": t5 - t4}, prims


def fast_stages(split: str, path: Path, config: FeatureConfig) -> tuple[dict[str, float], Any]:
    """Seconds per stage of the fast path for one scene, and its primitives."""
    t0 = time.perf_counter()
    columns = av2_columnar.read_scenario(path)
    t1 = time.perf_counter()
    arrays = av2_columnar.parse_map(map_path(path))
    t2 = time.perf_counter()
    centerlines = av2_columnar.lane_centerlines(arrays)
    t3 = time.perf_counter()
    num_steps = grid_steps(len(columns.timestamps_ns), split, path)
    tracks = av2_columnar.scenario_tracks(columns, num_steps, path)
    scene = build_scene(columns.scenario_id, columns.city, columns.timestamps_ns[:num_steps],
                        tracks, av2_columnar.map_content(arrays, centerlines), split, path)
    t4 = time.perf_counter()
    prims = build_primitives(scene, config)
    t5 = time.perf_counter()
    return {"parquet": t1 - t0, "map": t2 - t1, "centerlines": t3 - t2, "scene": t4 - t3,
            "features": t5 - t4}, prims


# --- the raw v1 shard layout (trajbench-cache/1), for the "before" column ----------------------


def write_raw_shard(path: Path, prims: list[Any]) -> None:
    """v1's layout: per key, the scenes' arrays concatenated (``a/k``) and their lengths."""
    tensors: dict[str, np.ndarray] = {}
    for key in prims[0].arrays:
        parts = [np.asarray(p.arrays[key]) for p in prims]
        if parts[0].ndim == 0 or key.startswith("scene/"):
            parts = [part[None] for part in parts]
        tensors[f"a/{key}"] = np.ascontiguousarray(np.concatenate(parts, axis=0))
        tensors[f"n/{key}"] = np.array([len(part) for part in parts], dtype=np.int64)
    save_safetensors(tensors, path, {"format": "trajbench-cache/1",
                                     "scenes": json.dumps([p.meta for p in prims])})


def raw_item_seconds(path: Path, config: FeatureConfig, n: int) -> float:
    """Median seconds of a v1 dataset item: memory-mapped slices copied, then `assemble`."""
    from safetensors.numpy import load_file

    mapped = load_file(str(path))  # reads the file once; slicing below is what v1 did per item
    offsets = {k[2:]: np.concatenate([[0], np.cumsum(v)]) for k, v in mapped.items()
               if k.startswith("n/")}
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        arrays = {}
        for key, off in offsets.items():
            part = mapped[f"a/{key}"][int(off[i]) : int(off[i + 1])]
            arrays[key] = np.array(part[0] if key.startswith("scene/") else part)
        assemble(arrays, config)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def item_seconds(cache_dir: Path, repeats: int = 3) -> float:
    """Median seconds of ``SceneDataset[i]`` (v2 shard read + assemble), shard readers warm."""
    dataset = SceneDataset(cache_dir)
    for i in range(len(dataset)):
        dataset[i]
    times = []
    for _ in range(repeats):
        for i in range(len(dataset)):
            t0 = time.perf_counter()
            dataset[i]
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def stage_pass(name: str, files: list[tuple[str, Path]]) -> dict[str, list[float]]:
    """One warm-up and one timed pass of path `name` over `files`, in this process.

    Run in a fresh process per pass (`stage_table`): the av2 path leaves a large heap behind,
    which slows whatever runs after it in the same process, and a real preprocess runs one path.
    """
    config = FeatureConfig.av2()
    run = {"av2": av2_stages, "fast": fast_stages}[name]
    times: dict[str, list[float]] = {stage: [] for stage in STAGES if stage != "write"}
    for rep in range(2):
        for split, path in files:
            seconds, _ = run(split, path, config)
            if rep:
                for stage, value in seconds.items():
                    times[stage].append(value)
    return times


def stage_table(files: list[tuple[str, Path]], repeats: int, work: Path) -> dict[str, Any]:
    """Mean ms per scene of every stage, both paths, and the v1 raw shards (one per split folder).

    Each pass runs in a fresh process; the passes alternate (av2, fast, av2, ...) so that drifts
    of a shared machine hit both paths alike.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    config = FeatureConfig.av2()
    totals: dict[str, dict[str, list[float]]] = {p: {s: [] for s in STAGES} for p in PATHS}
    spawn = multiprocessing.get_context("spawn")
    for _ in range(repeats):
        for name in PATHS:
            with ProcessPoolExecutor(max_workers=1, mp_context=spawn) as pool:
                for stage, values in pool.submit(stage_pass, name, files).result().items():
                    totals[name][stage].extend(values)
    # the two paths give the same primitives (tests/datasets/test_av2_columnar.py)
    fast = [build_primitives(Av2Adapter().load(path, split), config) for split, path in files]
    prims = {"av2": fast, "fast": fast}
    # one shard per split folder (v1 cannot hold 110-step and 50-step scenes in one shard)
    groups: dict[str, list[int]] = {}
    for i, (_, path) in enumerate(files):
        groups.setdefault(path.parents[1].name, []).append(i)
    shards: dict[str, dict[str, Path]] = {"av2": {}, "fast": {}}
    for _ in range(repeats):
        seconds = {"av2": 0.0, "fast": 0.0}
        for group, members in groups.items():
            shards["av2"][group] = work / "v1" / f"{group}.safetensors"
            shards["fast"][group] = work / f"v2-{group}" / "shards" / "shard-00000.safetensors"
            shards["av2"][group].parent.mkdir(parents=True, exist_ok=True)
            t0 = time.perf_counter()
            write_raw_shard(shards["av2"][group], [prims["av2"][i] for i in members])
            t1 = time.perf_counter()
            write_shard(shards["fast"][group], [str(files[i][1]) for i in members],
                        [(prims["fast"][i].meta, prims["fast"][i].arrays) for i in members], [])
            t2 = time.perf_counter()
            seconds["av2"] += t1 - t0
            seconds["fast"] += t2 - t1
        for name, value in seconds.items():
            totals[name]["write"].append(value / len(files))
    ms = {name: {stage: 1000 * float(np.mean(v)) for stage, v in stages.items()}
          for name, stages in totals.items()}
    return {"ms": ms, "v1_shards": shards["av2"]}


def print_stage_table(title: str, ms: dict[str, dict[str, float]], n: int) -> list[str]:
    lines = [f"### {title} ({n} scenes, 1 process, ms per scene)", "",
             "| stage | av2 path | fast path | ratio | what |", "|---|---|---|---|---|"]
    for stage in STAGES:
        a, f = ms["av2"][stage], ms["fast"][stage]
        lines.append(f"| {stage} | {a:.2f} | {f:.2f} | {a / f:.1f}x | {STAGE_NOTES[stage]} |")
    ta, tf = sum(ms["av2"].values()), sum(ms["fast"].values())
    lines.append(f"| **total** | **{ta:.2f}** | **{tf:.2f}** | **{ta / tf:.1f}x** | |")
    lines.append(f"| scenes/s | {1000 / ta:.1f} | {1000 / tf:.1f} | | |")
    return lines


def cache_section(result: dict[str, Any], av2_root: Path, work: Path) -> list[str]:
    """Bytes per scene and per key, v1 raw layout against v2, and the item read times.

    The v2 side is a real ``preprocess`` of the val split into one shard; the v1 side the raw
    layout of the same scenes (`write_raw_shard`, written by `stage_table`).
    """
    config = FeatureConfig.av2()
    v1_shard = result["v1_shards"]["val"]
    n = len(Av2Adapter().scenario_files(av2_root, "val"))
    report = preprocess(Av2Adapter(), av2_root, "val", work / "v2-cache", shard_size=n,
                        progress=False)
    v2_dir = report.cache_dir
    v1_bytes = v1_shard.stat().st_size / n
    v2_bytes = sum(f.stat().st_size for f in (v2_dir / "shards").iterdir()) / n
    per_key = stored_bytes_per_key(v2_dir)
    lines = ["", f"### Cache (the {n} real val scenes in one shard)", "",
             f"v1 raw layout {v1_bytes:,.0f} B/scene, v2 {v2_bytes:,.0f} B/scene "
             f"({v1_bytes / v2_bytes:.2f}x smaller)", "",
             "| key | raw B/scene (v1) | v2 B/scene (each key compressed alone) |",
             "|---|---|---|"]
    for key, sizes in sorted(per_key.items(), key=lambda kv: -kv[1]["raw"]):
        lines.append(f"| {key} | {sizes['raw']:,.0f} | {sizes['compressed']:,.0f} |")
    v1_item = raw_item_seconds(v1_shard, config, n)
    v2_item = item_seconds(v2_dir)
    lines += ["", f"dataset item (read + assemble), median: v1 {1000 * v1_item:.2f} ms, "
              f"v2 {1000 * v2_item:.2f} ms ({v2_item / v1_item:.2f}x)", ""]
    dataset = SceneDataset(v2_dir)
    for batch in (16, 64):
        samples = [dataset[i % len(dataset)] for i in range(batch)]
        rpe, plain = (_median_seconds(lambda s=samples, r=r: collate_scenes(s, with_rpe=r))
                      for r in (True, False))
        lines.append(f"collate B={batch}: {1000 * rpe:.1f} ms with RPE, {1000 * plain:.1f} ms "
                     "without")
    return lines


def _median_seconds(fn: Callable[[], Any], repeats: int = 5) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def copies_root(files: list[tuple[str, Path]], copies: int, work: Path) -> Path:
    """``copies`` x the real val scenes as ``ROOT/val/<id>-<k>/`` folders of symbolic links."""
    root = work / "copies"
    for k in range(copies):
        for split, path in files:
            if split != "val" or "fixture-variant" in str(path):
                continue
            folder = root / "val" / f"{path.parent.name}-{k}"
            folder.mkdir(parents=True, exist_ok=True)
            for source in (path, map_path(path)):
                (folder / source.name).symlink_to(source.resolve())
    return root


def preprocess_rate(reader: str, root: Path, workers: int, out: Path) -> float:
    """Scenes per second of one ``preprocess`` run (fresh cache folder `out`)."""
    t0 = time.perf_counter()
    report = preprocess(Av2Adapter(reader), root, "val", out, workers=workers, shard_size=16,
                        progress=False)
    seconds = time.perf_counter() - t0
    if report.failed:
        raise RuntimeError(f"preprocess {reader} failed on {report.failed} scenes")
    return report.succeeded / seconds


def preprocess_section(root: Path, workers: int, work: Path,
                       repeats: int = 5) -> tuple[list[str], float]:
    """End-to-end preprocess rates (scenes/s); also returns the fast path's 1-worker rate.

    The fast path's 1-worker and `workers`-worker runs alternate `repeats` times (medians and
    the median of the per-round ratios are reported: single runs on a shared machine vary by
    20 %); the av2 path runs once (it takes 5x as long).
    """
    one, many = [], []
    for k in range(repeats):
        one.append(preprocess_rate("fast", root, 1, work / f"pre-fast-1-{k}"))
        many.append(preprocess_rate("fast", root, workers, work / f"pre-fast-{workers}-{k}"))
    ref = preprocess_rate("av2", root, 1, work / "pre-av2-1")
    n = len(list((root / "val").iterdir()))
    fast1, fastw = statistics.median(one), statistics.median(many)
    ratios = ", ".join(f"{m / o:.2f}" for o, m in zip(one, many, strict=True))
    return ["", f"### preprocess end to end ({n} scenes: copies of the real val scenes)", "",
            f"- fast path, 1 worker: {fast1:.1f} scenes/s (median of {repeats})",
            f"- fast path, {workers} workers: {fastw:.1f} scenes/s (median of {repeats}); "
            f"{workers} workers / 1 per round: {ratios} (median "
            f"{statistics.median([m / o for o, m in zip(one, many, strict=True)]):.2f}x)",
            f"- av2 path, 1 worker: {ref:.1f} scenes/s (fast path {fast1 / ref:.1f}x)"], fast1


def av1_section(root: Path, repeats: int) -> list[str]:
    """The AV1 reader's stages on the real AV1 sample CSVs (no map files are public)."""
    from trajbench.datasets import argoverse1

    adapter = argoverse1.Av1Adapter()
    files = adapter.scenario_files(root, "sample")
    config = FeatureConfig.av1()
    times: dict[str, list[float]] = {"CSV (pandas)": [], "tracks": [], "features": []}
    for rep in range(repeats + 1):
        for path in files:
            t0 = time.perf_counter()
            frame = argoverse1._read_csv(path)
            t1 = time.perf_counter()
            argoverse1._tracks(path, frame, False)
            t2 = time.perf_counter()
            scene = adapter.load(path, "val")
            t3 = time.perf_counter()
            build_primitives(scene, config)
            t4 = time.perf_counter()
            if rep:
                for key, value in zip(times, (t1 - t0, t2 - t1, t4 - t3), strict=True):
                    times[key].append(value)
    parts = ", ".join(f"{k} {1000 * float(np.mean(v)):.2f}" for k, v in times.items())
    total = sum(1000 * float(np.mean(v)) for v in times.values())
    return ["", f"### AV1 reader ({len(files)} real CSVs, no map; ms per scene)", "",
            f"{parts}; total {total:.2f} ms = {1000 / total:.0f} scenes/s (the vector map is "
            "parsed once per city and cached, so it adds no per-scene cost)"]


BASELINE_SCRIPT = """
import sys, time
from pathlib import Path
from trajbench.data.preprocess import preprocess
from trajbench.datasets.argoverse2 import Av2Adapter
root, out = Path(sys.argv[1]), Path(sys.argv[2])
t0 = time.perf_counter()
report = preprocess(Av2Adapter(), root, "val", out, workers=1, shard_size=16, progress=False)
print(report.succeeded, report.failed, time.perf_counter() - t0)
"""


def baseline_section(checkout: Path, root: Path, work: Path, fast_rate: float) -> list[str]:
    """``preprocess`` of an older checkout (1 worker) on the same copies, in a subprocess.

    The checkout is imported through a folder of symbolic links laid out as the package
    installs (``trajbench/datasets`` -> ``datasets/``, as ``.ci/typecheck`` builds it).
    """
    import subprocess
    import sys

    view = work / "baseline-view" / "trajbench"
    view.mkdir(parents=True)
    for entry in (checkout / "trajbench").iterdir():
        (view / entry.name).symlink_to(entry.resolve())
    for name in ("datasets", "predictors", "leaderboards"):
        (view / name).symlink_to((checkout / name).resolve())
    env = {**os.environ, "PYTHONPATH": str(view.parent)}
    done = subprocess.run([sys.executable, "-c", BASELINE_SCRIPT, str(root),
                           str(work / "pre-baseline")], env=env, cwd=work, check=True,
                          capture_output=True, text=True)
    succeeded, failed, seconds = done.stdout.split()
    if int(failed):
        raise RuntimeError(f"the baseline preprocess failed on {failed} scenes")
    from trajbench.revision import git_revision

    rate = int(succeeded) / float(seconds)
    return [f"- baseline checkout {git_revision(checkout)} (av2 loaders, its features and v1 "
            f"cache), 1 worker: {rate:.1f} scenes/s (fast path {fast_rate / rate:.1f}x)"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared"
                                                 / "data"))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--copies", type=int, default=30)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--synthetic", type=int, default=0)
    parser.add_argument("--baseline", help="a checkout of an older revision: also time its "
                        "preprocess (1 worker) on the same copies")
    parser.add_argument("--out", help="also write the report to this markdown file")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="trajbench-bench-"))
    cpu = cpu_info()
    lines = [f"# bench_pipeline at {git_revision()}", "",
             f"CPU: {cpu.model}, {os.cpu_count()} cores, torch CPU capability "
             f"{cpu.capability}; repeats {args.repeats}", ""]
    files = real_files(Path(args.shared) / "av2")
    result = stage_table(files, args.repeats, work)
    lines += print_stage_table("Real AV2 samples", result["ms"], len(files))
    lines += cache_section(result, Path(args.shared) / "av2", work)
    av1_root = Path(args.shared) / "av1"
    if (av1_root / "sample").is_dir():
        lines += av1_section(av1_root, args.repeats)
    if args.copies:
        root = copies_root(files, args.copies, work)
        section, fast_rate = preprocess_section(root, args.workers, work)
        lines += section
        if args.baseline:
            lines += baseline_section(Path(args.baseline), root, work, fast_rate)
    if args.synthetic:
        from trajbench.datasets.synthetic import generate

        generate("av2", work / "synth", args.synthetic, seed=0, split="val",
                 workers=args.workers, progress=False)
        synth = [("val", p) for p in Av2Adapter().scenario_files(work / "synth", "val")]
        synth_result = stage_table(synth, args.repeats, work / "synth-stages")
        lines += [""] + print_stage_table("Synthetic AV2 scenes", synth_result["ms"], len(synth))
    lines.append(f"\n(work folder: {work})")
    text = "\n".join(lines)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
