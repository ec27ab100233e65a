"""Data commands: ``list``, ``data synth``, ``preprocess``, ``inspect``, ``import-checkpoint``
and ``quickstart``."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from trajbench.cli.options import (
    adapter_options,
    add_option_argument,
    add_set_argument,
    parse_assignments,
)
from trajbench.registry import DATASETS, PREDICTORS, build_adapter


def _param_count(entry) -> str:
    """Parameter count of a predictor built with its default config, for ``list --params``."""
    try:
        model = entry.build()
    except Exception as exc:  # a plugin that cannot be built still gets listed
        return f"[cannot build: {type(exc).__name__}]"
    return f"{sum(p.numel() for p in model.parameters()):>11,}"


def cmd_list(args: argparse.Namespace) -> int:
    for title, registry in (("predictors", PREDICTORS), ("datasets", DATASETS)):
        entries = list(registry)
        print(f"{title}:")
        if not entries:
            print("  (none registered)")
        width = max((len(e.name) for e in entries), default=0)
        for e in entries:
            params = f"  {_param_count(e)}" if args.params and registry is PREDICTORS else ""
            print(f"  {e.name:<{width}}{params}  {e.description}")
        for name, err in registry.load_errors.items():
            print(f"  {name:<{width}}  [failed to load: {err}]")
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    from trajbench.datasets.synthetic import generate

    report = generate(args.format, Path(args.out), args.scenes, seed=args.seed, split=args.split,
                      workers=args.workers, progress=not args.no_progress)
    folder = Path(args.out) / args.split
    print(f"wrote {args.scenes} {args.format} scenes ({args.split}) to {folder} in "
          f"{report.seconds:.1f} s")
    return 0


def cmd_preprocess(args: argparse.Namespace) -> int:
    from trajbench.data.preprocess import preprocess
    from trajbench.features.config import FeatureConfig

    adapter = build_adapter(args.dataset, adapter_options(args))
    overrides = parse_assignments(args.set, "--set")  # checked by FeatureConfig.for_dataset
    config = None
    if args.layout or overrides:
        layout = args.layout or adapter.data_format(Path(args.root), args.split)
        config = FeatureConfig.for_dataset(layout, **overrides)
    limits = {k: v for k, v in (("max_agents", args.max_agents), ("max_lanes", args.max_lanes))
              if v is not None}
    report = preprocess(adapter, args.root, args.split, args.out, config=config,
                        workers=args.workers, shard_size=args.shard_size, limit=args.limit,
                        progress=not args.no_progress, dataset_name=args.dataset, **limits)
    print(report.summary())
    where = f"split {args.split!r} under {args.root}"
    if report.total == 0:
        print(f"error: {where}: no scenario files found", file=sys.stderr)
        return 2
    if report.succeeded == 0:
        print(f"error: {where}: none of the {report.total} scenario(s) could be preprocessed "
              f"({report.failed} failed)", file=sys.stderr)
        return 2
    if args.strict and report.failed:
        print(f"error: {where}: {report.failed} of {report.total} scenario(s) failed "
              "(--strict)", file=sys.stderr)
        return 2
    return 0


def _inspect_adapter(path: Path, dataset: str | None, options: dict):
    """The registry's adapter for `path` (``--dataset``, or the first that handles the file)."""
    if path.is_dir():
        found = sorted(path.glob("scenario_*.parquet"))
        if not found:
            raise ValueError(f"{path}: no scenario_*.parquet in this folder")
        path = found[0]
    names = [dataset] if dataset else [e.name for e in DATASETS]
    for name in names:
        try:
            adapter = build_adapter(name, options)
        except ValueError:  # this adapter takes no map folder
            if dataset:
                raise
            adapter = build_adapter(name)
        if dataset or adapter.handles(path):
            return adapter, path
    known = ", ".join(e.name for e in DATASETS)
    raise ValueError(f"{path}: no registered dataset ({known}) reads this file; expected an "
                     "AV2 scenario .parquet (or its folder) or an AV1 .csv")


def _guess_split(path: Path, dataset: str) -> str:
    candidates = (path.parent.parent.name, path.parent.name, path.parent.parent.parent.name)
    for name in candidates:
        if name in ("train", "val", "test"):
            return name
    if dataset == "av2":
        import pyarrow.parquet as pq

        try:
            steps = pq.read_table(path, columns=["timestep"]).column("timestep").to_pylist()
        except Exception:  # the adapter reports unreadable files properly
            return "val"
        return "test" if steps and max(steps) < 50 else "val"
    return "val"


def scene_summary(scene) -> dict:
    """Machine-readable summary of a `Scene` (used by ``inspect --json``)."""
    from trajbench.scene import TrackCategory

    t = scene.tracks
    return {
        "scenario_id": scene.meta.scenario_id,
        "dataset": scene.meta.dataset,
        "split": scene.meta.split,
        "city": scene.meta.city,
        "source": scene.meta.source,
        "num_steps": scene.num_steps,
        "observed_steps": scene.meta.observed_steps,
        "future_steps": scene.meta.future_steps,
        "map_available": scene.meta.map_available,
        "focal_track_id": scene.focal_id,
        "tracks": [
            {"id": t.ids[i], "object_type": t.object_types[i].value,
             "category": TrackCategory(int(t.categories[i])).name.lower(),
             "valid_steps": int(t.num_valid_steps[i])}
            for i in range(len(t))
        ],
        "lane_segment_ids": scene.map.lane_ids,
        "num_drivable_areas": len(scene.map.drivable_areas),
        "num_pedestrian_crossings": len(scene.map.crossings),
        "has_drivable_raster": scene.map.raster is not None,
    }


def cmd_inspect(args: argparse.Namespace) -> int:
    from collections import Counter

    from trajbench.scene import SceneError

    adapter, path = _inspect_adapter(Path(args.path), args.dataset, adapter_options(args))
    split = args.split or _guess_split(path, adapter.name)
    try:
        scene = adapter.load(path, split)
    except SceneError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    info = scene_summary(scene)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    cats = Counter(tr["category"] for tr in info["tracks"])
    types = Counter(tr["object_type"] for tr in info["tracks"])
    dt = float(scene.timestamps[1] - scene.timestamps[0]) if scene.num_steps > 1 else 0.0
    print(f"scenario {info['scenario_id']}  ({info['dataset']}, split {split}, city "
          f"{info['city']})")
    print(f"  source: {info['source']}")
    print(f"  frames: {info['num_steps']} steps = {info['observed_steps']} observed + "
          f"{info['future_steps']} future, dt {dt:.3f} s")
    print(f"  tracks: {len(info['tracks'])}  by category: "
          + ", ".join(f"{k} {v}" for k, v in sorted(cats.items())))
    print("          by type: " + ", ".join(f"{k} {v}" for k, v in types.most_common()))
    focal = next(tr for tr in info["tracks"] if tr["category"] == "focal")
    print(f"  focal: {focal['id']} ({focal['object_type']}), valid {focal['valid_steps']}/"
          f"{info['num_steps']} steps")
    print(f"  map: {len(info['lane_segment_ids'])} lane segments, {info['num_drivable_areas']} "
          f"drivable areas, {info['num_pedestrian_crossings']} pedestrian crossings"
          + (", drivable raster" if info["has_drivable_raster"] else "")
          + ("" if info["map_available"] else " (no map)"))
    return 0


def cmd_import_checkpoint(args: argparse.Namespace) -> int:
    import torch

    from trajbench.predictors.dgfnet.importer import from_reference_checkpoint

    model = from_reference_checkpoint(args.checkpoint)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"predictor": "dgfnet", "state_dict": model.state_dict()}, out)
    count = sum(p.numel() for p in model.parameters())
    print(f"imported {args.checkpoint} into trajbench's dgfnet ({count:,} parameters); "
          f"wrote {out} (load with torch.load(path, weights_only=True))")
    return 0


def cmd_quickstart(args: argparse.Namespace) -> int:
    from trajbench.data.batch import SceneDataset, collate_scenes
    from trajbench.data.preprocess import preprocess
    from trajbench.datasets.synthetic import generate

    out = Path(args.out)
    t0 = time.perf_counter()
    print(f"[1/3] synthesising {args.scenes} AV2-format scenes into {out / 'data'}")
    generate("av2", out / "data", args.scenes, seed=args.seed, split="train",
             workers=args.workers, progress=True)
    print(f"[2/3] preprocessing into {out / 'cache'}")
    report = preprocess(build_adapter("synthetic"), out / "data", "train", out / "cache",
                        workers=args.workers, shard_size=16, dataset_name="synthetic")
    print(report.summary())
    print("[3/3] one padded batch from the cache:")
    ds = SceneDataset(report.cache_dir)
    batch = collate_scenes([ds[i] for i in range(min(8, len(ds)))])
    for key in ("agents/history", "agents/future", "lanes/features", "rpe"):
        print(f"  {key:<16} {tuple(batch[tuple(key.split('/'))].shape)}")
    agents = batch["agents", "mask"].sum(1).float()
    print(f"  agents per scene: mean {agents.mean():.1f}, lanes per scene: mean "
          f"{batch['lanes', 'mask'].sum(1).float().mean():.1f}")
    print(f"done in {time.perf_counter() - t0:.1f} s; cache at {report.cache_dir}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the data commands to the ``trajbench`` parser."""
    p = sub.add_parser("list", help="registered predictors and datasets")
    p.add_argument("--params", action="store_true", help="also print each predictor's "
                   "parameter count (default config)")
    p.set_defaults(func=cmd_list)

    data = sub.add_parser("data", help="data utilities (synth)")
    data_sub = data.add_subparsers(dest="data_command", metavar="ACTION", required=True)
    p = data_sub.add_parser("synth", help="write procedural synthetic AV2/AV1-format files",
                            description="Write a deterministic synthetic dataset in real AV2 "
                                        "(parquet + map JSON) or AV1 (CSV + vector-map XML + "
                                        "raster) format.")
    p.add_argument("--format", choices=("av2", "av1"), required=True)
    p.add_argument("--out", required=True, help="output root (files go to OUT/<split>/...)")
    p.add_argument("--scenes", type=int, required=True, help="number of scenes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--split", default="train", help="train, val or test (test: history only)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("preprocess", help="compute features into a sharded, resumable cache",
                       description="Featurise every scenario of a split (parallel, resumable: "
                                   "re-run the same command after an interruption). Bad "
                                   "scenarios are reported and skipped; the exit status is 2 "
                                   "when none succeeded (or, with --strict, when any failed).")
    p.add_argument("--dataset", required=True, help="registry name: av2, av1, synthetic, ...")
    p.add_argument("--root", required=True, help="dataset root (contains the split folders)")
    p.add_argument("--split", required=True)
    p.add_argument("--out", required=True, help="cache parent folder")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--shard-size", type=int, default=128)
    p.add_argument("--limit", type=int, default=None, help="only the first N scenarios")
    p.add_argument("--max-agents", type=int, default=None,
                   help="skip (and report) a scene with more agents (default 2000)")
    p.add_argument("--max-lanes", type=int, default=None,
                   help="skip (and report) a scene with more lane segments (default 4000)")
    p.add_argument("--map-dir", default=None,
                   help="deprecated alias of --option map_dir=DIR (AV1 map_files folder)")
    p.add_argument("--layout", choices=("av1", "av2"), default=None,
                   help="feature layout (default: the dataset's)")
    add_set_argument(p, "FeatureConfig field")
    add_option_argument(p)
    p.add_argument("--strict", action="store_true",
                   help="exit with status 2 when any scenario failed (default: only when none "
                        "succeeded); the cache is written either way")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_preprocess)

    p = sub.add_parser("inspect", help="summarise one scenario file",
                       description="Summarise a scenario: tracks by category and type, lanes, "
                                   "frames. PATH is an AV2 scenario parquet (or its folder) or "
                                   "an AV1 CSV.")
    p.add_argument("path", metavar="PATH")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--split", default=None, help="default: from the path (train/val/test)")
    p.add_argument("--dataset", default=None,
                   help="registry name (default: the first registered dataset that reads PATH)")
    add_option_argument(p)
    p.add_argument("--map-dir", default=None, help=argparse.SUPPRESS)  # deprecated alias
    p.set_defaults(func=cmd_inspect)

    p = sub.add_parser("import-checkpoint", help="import an authors' DGFNet checkpoint",
                       description="Load a checkpoint or state dict saved by the reference "
                                   "DGFNet code (strict key and shape check) and write it as a "
                                   "trajbench dgfnet state dict.")
    p.add_argument("checkpoint", help="reference .pt/.tar file (state dict, or a dict holding it)")
    p.add_argument("--out", required=True, help="output .pt file")
    p.set_defaults(func=cmd_import_checkpoint)

    p = sub.add_parser("quickstart", help="synthesise, preprocess and batch a small dataset",
                       description="The embedded default job: synthesise a small AV2-format "
                                   "dataset, preprocess it into a cache, print a summary.")
    p.add_argument("--out", default="quickstart", help="working folder (default: ./quickstart)")
    p.add_argument("--scenes", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.set_defaults(func=cmd_quickstart)
