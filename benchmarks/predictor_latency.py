"""Parameters and batch-1 forward latency of every registered predictor, in one table.

Usage: ``python benchmarks/predictor_latency.py [--json OUT.json] [--threads 2] [--scenes 4]
[--repeats 10] [--predictors 'dgfnet*' ...]``.

Every predictor sees the same inputs: ``--scenes`` synthetic Argoverse 1 scenes (with maps)
written by the generator and featurised by the real pipeline, one scene per batch. Latency is the
median over scenes and repeats (`trajbench.evaluation.efficiency.forward_latency`).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import torch
from tabulate import tabulate

from trajbench.data.batch import SceneDataset, collate_scenes
from trajbench.data.preprocess import preprocess
from trajbench.datasets.synthetic import generate
from trajbench.datasets.synthetic_source import SyntheticAdapter
from trajbench.evaluation.efficiency import forward_latency, parameter_count
from trajbench.registry import PREDICTORS


def scene_batches(n_scenes: int, seed: int, work: Path) -> list:
    generate("av1", work / "data", n_scenes, seed=seed, split="val", progress=False)
    report = preprocess(SyntheticAdapter(), work / "data", "val", work / "cache", progress=False)
    ds = SceneDataset(report.cache_dir)
    return [collate_scenes([ds[i]]) for i in range(len(ds))]


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="also write the rows here")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--scenes", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--predictors", nargs="*", default=["*"], help="registry name patterns")
    args = parser.parse_args(argv)
    names = sorted({n for pattern in args.predictors for n in PREDICTORS.names(pattern)})
    with tempfile.TemporaryDirectory() as tmp:
        batches = scene_batches(args.scenes, args.seed, Path(tmp))
    sizes = [
        (int(b["agents", "mask"].sum()), int(b["lanes", "mask"].sum())) for b in batches
    ]
    rows = []
    for name in names:
        torch.manual_seed(0)
        model = PREDICTORS.get(name).build()
        lat = forward_latency(model, batches, args.repeats, threads=args.threads)
        rows.append(
            {
                "predictor": name,
                "parameters": parameter_count(model),
                "latency_b1_ms": 1000 * lat.median_s,
                "latency_b1_min_ms": 1000 * lat.min_s,
            }
        )
    print(f"scenes (actors x lane segments): {sizes}; threads {args.threads}")
    print(tabulate(rows, headers="keys", floatfmt=".1f", intfmt=","))
    if args.json:
        meta = {"threads": args.threads, "scene_sizes": sizes, "torch": torch.__version__}
        Path(args.json).write_text(json.dumps({"rows": rows, **meta}, indent=2))
    return rows


if __name__ == "__main__":
    main()
