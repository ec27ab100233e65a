"""Benchmark the data pipeline: preprocessing throughput, cache bytes per scene, collation time.

Usage::

    python benchmarks/bench_pipeline.py [--shared ../shared/data] [--synthetic 200] [--workers 2]

Measures, in one run so that ratios are comparable:

* preprocess throughput (scenes/s) on the real AV2 samples (val + test + fixture-variant) and on
  ``--synthetic`` generated AV2 scenes, split into load (adapter) and feature time;
* cache bytes per scene (shard files / scenes) and the largest feature keys;
* dataset item time (shard read + assemble, plain and mirrored);
* batch collation time (``collate_scenes``, with and without the RPE) for batch sizes 16 / 64.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from trajbench.data.batch import SceneDataset, collate_scenes
from trajbench.data.cache import FeatureCache
from trajbench.data.preprocess import preprocess
from trajbench.datasets.argoverse2 import Av2Adapter
from trajbench.features.builder import build_features


def time_stages(adapter, root: Path, splits: list[str]) -> tuple[int, float, float]:
    """(scenes, load seconds, feature seconds), in this process."""
    load_s = feat_s = 0.0
    n = 0
    for split in splits:
        for path in adapter.scenario_files(root, split):
            t0 = time.perf_counter()
            scene = adapter.load(path, split if split == "test" else "val")
            t1 = time.perf_counter()
            build_features(scene)
            feat_s += time.perf_counter() - t1
            load_s += t1 - t0
            n += 1
    return n, load_s, feat_s


def cache_bytes(cache_dir: Path) -> tuple[float, dict[str, float]]:
    cache = FeatureCache(cache_dir)
    total = sum(p.stat().st_size for p in (cache_dir / "shards").glob("*.safetensors"))
    per_key: dict[str, float] = {}
    for i in range(len(cache)):
        for key, arr in cache.arrays(i).items():
            per_key[key] = per_key.get(key, 0.0) + arr.nbytes
    return total / len(cache), {k: v / len(cache) for k, v in per_key.items()}


def time_getitem(cache_dir: Path, mirror_mode: str | None) -> float:
    """Median seconds of ``SceneDataset[i]`` (shard read + mirror + assemble)."""
    ds = SceneDataset(cache_dir, mirror_mode=mirror_mode, mirror_prob=1.0)
    times = []
    for i in range(len(ds)):
        t0 = time.perf_counter()
        ds[i]
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def time_collate(cache_dir: Path, batch_size: int, with_rpe: bool, repeats: int = 5) -> float:
    ds = SceneDataset(cache_dir)
    idx = np.arange(batch_size) % len(ds)
    samples = [ds[int(i)] for i in idx]
    collate_scenes(samples, with_rpe=with_rpe)  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        collate_scenes(samples, with_rpe=with_rpe)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", default=str(Path(__file__).resolve().parents[2] / "shared"
                                                 / "data"))
    parser.add_argument("--synthetic", type=int, default=200)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    adapter = Av2Adapter()
    work = Path(tempfile.mkdtemp(prefix="trajbench-bench-"))
    results = []

    av2_root = Path(args.shared) / "av2"
    if av2_root.is_dir():
        n, load_s, feat_s = time_stages(adapter, av2_root, ["val", "test", "fixture-variant"])
        print(f"real AV2 ({n} scenes, 1 process): load {1000 * load_s / n:.1f} ms/scene, "
              f"features {1000 * feat_s / n:.1f} ms/scene -> {n / (load_s + feat_s):.1f} "
              "scenes/s")
        t0 = time.perf_counter()
        report = preprocess(adapter, av2_root, "val", work / "real", workers=args.workers,
                            shard_size=4, progress=False)
        results.append(("real AV2 val", report, time.perf_counter() - t0))

    if args.synthetic:
        from trajbench.datasets.synthetic import generate

        t0 = time.perf_counter()
        generate("av2", work / "synth", args.synthetic, seed=0, split="train",
                 workers=args.workers, progress=False)
        print(f"synthesised {args.synthetic} AV2 scenes in {time.perf_counter() - t0:.1f} s")
        n, load_s, feat_s = time_stages(adapter, work / "synth", ["train"])
        print(f"synthetic AV2 ({n} scenes, 1 process): load {1000 * load_s / n:.1f} ms/scene, "
              f"features {1000 * feat_s / n:.1f} ms/scene")
        t0 = time.perf_counter()
        report = preprocess(adapter, work / "synth", "train", work / "synth-cache",
                            workers=args.workers, shard_size=32, progress=False)
        results.append(("synthetic AV2", report, time.perf_counter() - t0))

    for name, report, seconds in results:
        per_scene, per_key = cache_bytes(report.cache_dir)
        top = sorted(per_key.items(), key=lambda kv: -kv[1])[:4]
        print(f"{name}: preprocess {report.succeeded} scenes with {args.workers} workers in "
              f"{seconds:.2f} s = {report.succeeded / seconds:.1f} scenes/s; cache "
              f"{per_scene / 1024:.0f} KiB/scene (largest: "
              + ", ".join(f"{k} {v / 1024:.0f} KiB" for k, v in top) + ")")
        print(f"  load + assemble one scene: {1000 * time_getitem(report.cache_dir, None):.2f} ms"
              f" ({1000 * time_getitem(report.cache_dir, 'fixed'):.2f} ms mirrored)")
        for bs in (16, 64):
            with_rpe = time_collate(report.cache_dir, bs, True)
            without = time_collate(report.cache_dir, bs, False)
            print(f"  collate B={bs}: {1000 * with_rpe:.1f} ms with RPE, {1000 * without:.1f} ms "
                  "without")
    print(f"(work folder: {work})")


if __name__ == "__main__":
    main()
