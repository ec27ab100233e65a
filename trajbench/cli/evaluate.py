"""The ``eval``, ``score``, ``ensemble`` and ``reproduce`` subcommands (see `trajbench.cli`).

A prediction store argument (``--predictions``) is a ``.parquet`` file or a folder holding
``predictions.parquet`` (what ``eval --out DIR`` and ``ensemble --out DIR`` write).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _options(pairs: list[str]) -> dict:
    from trajbench.cli import _parse_options

    return _parse_options(pairs)


def store_path(path: str | Path) -> Path:
    """``path`` itself, or ``path/predictions.parquet`` for a folder."""
    p = Path(path)
    return p / "predictions.parquet" if p.is_dir() or not p.suffix else p


def _horizon_overrides(predictor: str, overrides: dict, dataset: str, root: str, split: str,
                       options: dict) -> dict:
    """A training-free predictor with a ``future_steps`` field predicts the data's horizon
    (AV1 30, AV2 60 steps) unless ``--set future_steps=...`` says otherwise."""
    from dataclasses import fields, is_dataclass

    from trajbench.features.config import FeatureConfig
    from trajbench.registry import DATASETS, PREDICTORS

    config = PREDICTORS.get(predictor).config
    if "future_steps" in overrides or not (
        is_dataclass(config) and "future_steps" in {f.name for f in fields(config)}
    ):
        return overrides
    layout = DATASETS.get(dataset).build(**options).data_format(Path(root), split)
    return {**overrides, "future_steps": FeatureConfig.for_dataset(layout).future_steps}


def cmd_eval(args: argparse.Namespace) -> int:
    import torch

    from trajbench.engine.evaluate import evaluate
    from trajbench.evaluation.store import Provenance
    from trajbench.experiments.specs import _digest
    from trajbench.registry import PREDICTORS

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.run:
        from trajbench.engine.runs import load_model

        model, info = load_model(args.run, args.checkpoint, device=args.device)
        spec = info["spec"]
        dataset, options = spec["dataset"], dict(spec["options"])
        root = args.root or spec["root"]
        limit = args.limit if args.limit is not None else (
            spec.get("limit_val") if args.split == "val" else None)
        provenance = Provenance(dataset, args.split, spec["predictor"], run_id=info["run_id"],
                                checkpoint=info["checkpoint"], config_hash=info["run_id"],
                                extra={"epoch": info["epoch"], "seed": spec["seed"]})
        cache = Path(args.cache) if args.cache else Path(args.run).resolve().parent / "cache"
    else:
        if not (args.predictor and args.dataset and args.root):
            raise SystemExit("error: eval needs --run RUN_DIR, or --predictor, --dataset and "
                             "--root")
        overrides = _horizon_overrides(args.predictor, _options(args.set), args.dataset,
                                       args.root, args.split, _options(args.option))
        model = PREDICTORS.get(args.predictor).build(**overrides)
        if any(p.requires_grad for p in model.parameters()):
            print(f"note: {args.predictor} is evaluated with untrained (random) weights")
        dataset, root, options, limit = args.dataset, args.root, _options(args.option), args.limit
        provenance = Provenance(dataset, args.split, args.predictor, config_hash=_digest(
            {"predictor": args.predictor, "overrides": overrides}))
        cache = Path(args.cache) if args.cache else Path(args.out).resolve().parent / "cache"
    result = evaluate(model, provenance, root, args.out, cache, options, limit,
                      args.batch_size, args.device, progress=not args.no_progress)
    print(f"predictions: {result.store_path}")
    if result.metrics is not None:
        print(json.dumps(result.metrics["metrics"], indent=1, default=float))
        print(f"metrics: {result.metrics_path}")
    return 0


def cmd_score(args: argparse.Namespace) -> int:
    from trajbench.evaluation.ground_truth import load_ground_truth
    from trajbench.evaluation.scoring import score_store
    from trajbench.evaluation.store import PredictionStore
    from trajbench.registry import DATASETS

    if args.submission:
        return _score_submission(args)
    store = PredictionStore.read(store_path(args.predictions))
    adapter = DATASETS.get(args.dataset).build(**_options(args.option))
    split = args.split or store.provenance.split
    truth, failures = load_ground_truth(adapter, Path(args.root), split,
                                        scenario_ids=list(store.scenarios()),
                                        progress=not args.no_progress)
    protocol = args.protocol or (
        "av1" if adapter.data_format(Path(args.root), split) == "av1" else "av2")
    result = score_store(store, truth, protocol=protocol)
    result["ground_truth_failures"] = failures
    text = json.dumps(result, indent=1, default=float)
    if args.json:
        from trajbench.io import atomic_write_text

        atomic_write_text(Path(args.json), text)
        print(f"wrote {args.json}")
    print(json.dumps({"protocol": protocol, **result["metrics"]}, indent=1, default=float))
    return 0


def _score_submission(args: argparse.Namespace) -> int:
    """``score --submission``: an AV2 parquet / AV1 h5 challenge file against ground truth."""
    from trajbench.submission.local import score_submission

    if not args.split:
        raise SystemExit("error: --split is required with --submission (a submission file "
                         "does not record its split)")
    result = score_submission(args.submission, args.dataset, Path(args.root), args.split,
                              _options(args.option), args.protocol, partial=args.partial,
                              progress=not args.no_progress)
    if args.json:
        from trajbench.io import atomic_write_text

        atomic_write_text(Path(args.json), json.dumps(result, indent=1, default=float))
        print(f"wrote {args.json}")
    print(json.dumps({"protocol": result["protocol"], **result["metrics"]}, indent=1,
                     default=float))
    return 0


def cmd_ensemble(args: argparse.Namespace) -> int:
    from trajbench.evaluation.ensemble_stores import ensemble_stores
    from trajbench.evaluation.store import PredictionStore

    stores = [PredictionStore.read(store_path(p)) for p in args.predictions]
    if len(stores) < 2:
        raise SystemExit("error: an ensemble needs at least two prediction stores")
    merged = ensemble_stores(stores, k=args.k, seed=args.seed, multi_world=args.multi_world)
    out = store_path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    merged.write(out)
    print(f"ensemble of {len(stores)} stores ({len(merged)} tracks): {out}")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from trajbench.experiments.reproduce import plan_commands, reproduce
    from trajbench.experiments.specs import list_tables, load_table

    if args.list:
        for name in list_tables():
            spec = load_table(name)
            kinds = {"rows": "trains every row", "ensemble": "trains the seeds, ensembles them",
                     "hard_samples": f"ranks scenes by {spec.rank_by}",
                     "efficiency": "times a batch-1 forward"}
            print(f"{name:<13} {spec.title} [{len(spec.rows)} rows, {spec.seeds} seed(s), "
                  f"{kinds[spec.kind]}; split {spec.split}]")
        return 0
    setup = _setup(args)
    if args.plan:
        lines = plan_commands(load_table(args.table), setup)
        print("\n".join(lines) if lines else "# every run of this table is finished")
        return 0
    result, md, _ = reproduce(args.table, setup, aggregate_only=args.aggregate)
    print(md.read_text())
    return 0


def _setup(args: argparse.Namespace):
    """The `ReproduceSetup` of the options shared by ``reproduce`` and ``compare``."""
    from trajbench.experiments.reproduce import ReproduceSetup
    from trajbench.experiments.specs import LEADERBOARDS, SCALES

    scale = SCALES[args.scale].with_(
        epochs=args.epochs, batch_size=args.batch_size, synthetic_train=args.train_scenes,
        synthetic_val=args.val_scenes,
    )
    return ReproduceSetup(
        dataset=args.dataset, root=Path(args.root) if args.root else None,
        options=_options(args.option), scale=scale, seeds=args.seeds,
        workdir=Path(args.workdir), results_dir=Path(args.results or LEADERBOARDS / "results"),
        progress=not args.no_progress,
    )


def cmd_compare(args: argparse.Namespace) -> int:
    from trajbench.experiments.compare import compare

    _, md, _ = compare(args.predictors, _setup(args), with_defaults=not args.no_defaults)
    print(md.read_text())
    return 0


def cmd_new_predictor(args: argparse.Namespace) -> int:
    from trajbench.plugin_template import write_template

    written = write_template(args.name, args.out, force=args.force)
    for path in written:
        print(f"wrote {path}")
    print(f"next: pip install -e {args.out} && trajbench list && pytest {args.out}/tests")
    return 0


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", default="synthetic")
    p.add_argument("--root", help="dataset root (synthetic: generated under --workdir)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--scale", default="smoke", choices=("smoke", "small", "paper"))
    p.add_argument("--seeds", type=int, help="seeds per learned row (default: the table's)")
    p.add_argument("--workdir", default="trajbench-work", help="runs, caches and data")
    p.add_argument("--results", help="results folder (default: leaderboards/results)")
    p.add_argument("--epochs", type=int, help="override the scale's epochs")
    p.add_argument("--batch-size", type=int, help="override the scale's batch size")
    p.add_argument("--train-scenes", type=int, help="override the synthetic train size")
    p.add_argument("--val-scenes", type=int, help="override the synthetic val size")
    p.add_argument("--no-progress", action="store_true")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``eval``, ``score``, ``ensemble`` and ``reproduce`` to the ``trajbench`` parser."""
    p = sub.add_parser("eval", help="predict a split into a prediction store and score it")
    p.add_argument("--run", help="a training run folder (trajbench train --out)")
    p.add_argument("--checkpoint", default="best", help="best | last | a checkpoint path")
    p.add_argument("--predictor", help="a registry name (for predictors that need no training)")
    p.add_argument("--dataset")
    p.add_argument("--root", help="dataset root (default for --run: the run's own)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--split", default="val")
    p.add_argument("--limit", type=int, help="only the first N scenarios of the split")
    p.add_argument("--out", required=True,
                   help="output folder: predictions.parquet and metrics.json")
    p.add_argument("--cache", help="feature cache root (default: beside the run / output)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("score", help="metrics of a prediction store or a challenge submission "
                                     "against ground truth")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--predictions", help="a store (.parquet or its folder)")
    what.add_argument("--submission", help="an AV2 .parquet / AV1 .h5 challenge submission")
    p.add_argument("--partial", action="store_true",
                   help="--submission: score a file that covers only part of the split")
    p.add_argument("--dataset", required=True)
    p.add_argument("--root", required=True)
    p.add_argument("--split", help="default: the store's split")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--protocol", choices=("av1", "av2", "av2_multi"),
                   help="default: from the data format (av1, or av2 single-agent)")
    p.add_argument("--json", help="also write the full result here")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_score)

    p = sub.add_parser("ensemble", help="K-means ensemble of prediction stores into a new store")
    p.add_argument("--predictions", nargs="+", required=True)
    p.add_argument("--out", required=True, help="output .parquet (or folder)")
    p.add_argument("--k", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--multi-world", action="store_true",
                   help="cluster whole AV2 worlds (all scored tracks jointly)")
    p.set_defaults(func=cmd_ensemble)

    p = sub.add_parser(
        "reproduce", help="train and evaluate every row of a paper table, write the table",
        description="Runs every pending job of TABLE (resumable), then writes "
                    "leaderboards/results/<table>-<dataset>-<scale>.md and .json. With no "
                    "arguments: the ablation table on the synthetic default at smoke scale.")
    p.add_argument("table", nargs="?", default="ablation")
    p.add_argument("--list", action="store_true", help="list the tables and what each needs")
    p.add_argument("--plan", action="store_true",
                   help="print one shell command per pending run instead of running")
    p.add_argument("--aggregate", action="store_true",
                   help="only build the table from the runs that are finished")
    _add_run_options(p)
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser(
        "compare", help="your predictors beside DGFNet and the baselines (same protocol)",
        description="Trains and evaluates every predictor (resumable), then writes "
                    "leaderboards/results/compare-<dataset>-<scale>.md and .json: accuracy, "
                    "parameters, batch-1 latency, and breakdowns by difficulty.")
    p.add_argument("--predictors", nargs="+", required=True, help="registry names")
    p.add_argument("--no-defaults", action="store_true",
                   help="do not add constant_velocity, lanegcn and dgfnet")
    _add_run_options(p)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("new-predictor", help="write a predictor plugin package to start from",
                       description="Writes DIR/pyproject.toml (with the trajbench.predictors "
                                   "entry point), DIR/NAME/__init__.py (config, model, loss), "
                                   "DIR/tests/test_NAME.py and DIR/README.md.")
    p.add_argument("name", help="registry name of the new predictor (e.g. my_predictor)")
    p.add_argument("--out", required=True, help="folder to write the package into")
    p.add_argument("--force", action="store_true", help="overwrite existing files")
    p.set_defaults(func=cmd_new_predictor)
