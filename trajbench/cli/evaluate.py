"""``trajbench eval`` (argv ↔ `EvalRequest`, then `trajbench.engine.evaluate`), ``score`` (a
store or a challenge submission against ground truth) and ``ensemble`` (K-means of stores)."""

from __future__ import annotations

import argparse
from pathlib import Path

from trajbench.cli.options import (
    adapter_options,
    add_option_argument,
    add_set_argument,
    format_assignments,
    parse_assignments,
    store_path,
)
from trajbench.cli.train import (
    DETERMINISTIC_HELP,
    add_device_argument,
    add_precision_argument,
    add_workers_argument,
)
from trajbench.engine.requests import EvalRequest

_DEFAULTS = EvalRequest(out=Path(), run=Path())


def eval_request(args: argparse.Namespace) -> EvalRequest:
    """The `EvalRequest` of parsed ``trajbench eval`` arguments."""
    return EvalRequest(
        out=Path(args.out), split=args.split, run=Path(args.run) if args.run else None,
        checkpoint=args.checkpoint, predictor=args.predictor, dataset=args.dataset,
        root=Path(args.root) if args.root else None,
        options=parse_assignments(args.option, "--option"),
        overrides=parse_assignments(args.set, "--set"), limit=args.limit,
        cache=Path(args.cache) if args.cache else None, batch_size=args.batch_size,
        device=args.device, precision=args.precision, threads=args.threads,
        workers=args.workers, deterministic=args.deterministic, progress=not args.no_progress,
        tracks=args.tracks, store_coordinates=args.store_coordinates)


def eval_argv(request: EvalRequest) -> list[str]:
    """``trajbench eval`` arguments of `request` (the inverse of `eval_request`)."""
    r, d = request, _DEFAULTS
    argv = ["eval"]
    value: object  # the flags' values differ in type (paths, strings, numbers, None)
    default: object
    for flag, value, default in (("--run", r.run, None), ("--checkpoint", r.checkpoint,
                                                           d.checkpoint),
                                 ("--predictor", r.predictor, None),
                                 ("--dataset", r.dataset, None), ("--root", r.root, None)):
        if value != default:
            argv += [flag, str(value)]
    argv += format_assignments("--option", r.options) + format_assignments("--set", r.overrides)
    argv += ["--split", r.split, "--out", str(r.out)]
    for flag, value, default in (("--limit", r.limit, None), ("--cache", r.cache, None),
                                 ("--batch-size", r.batch_size, d.batch_size),
                                 ("--device", r.device, d.device),
                                 ("--precision", r.precision, d.precision),
                                 ("--threads", r.threads, None),
                                 ("--workers", r.workers, None),
                                 ("--tracks", r.tracks, d.tracks),
                                 ("--store-coordinates", r.store_coordinates,
                                  d.store_coordinates)):
        if value != default:
            argv += [flag, str(value)]
    if r.deterministic:
        argv.append("--deterministic")
    if not r.progress:
        argv.append("--no-progress")
    return argv


def cmd_eval(args: argparse.Namespace) -> int:
    from trajbench.engine import evaluate

    result = evaluate(eval_request(args))
    print(f"predictions: {result.store_path}")
    if result.metrics is not None:
        from trajbench.evaluation.scoring import score_summary

        print(score_summary(result.metrics.protocol_scores()))
        skipped = result.metrics.skipped_scenarios
        if skipped:
            print(f"note: {len(skipped)} scenario(s) of the split could not be preprocessed "
                  f"and are not scored (listed in metrics.json)")
        failures = result.metrics.ground_truth_failures
        if failures:
            print(f"note: the ground truth of {len(failures)} scenario(s) could not be read; "
                  f"they are not scored (listed in metrics.json)")
        print(f"metrics: {result.metrics_path}")
    return 0


def cmd_score(args: argparse.Namespace) -> int:
    from trajbench.evaluation.scoring import score_split, score_summary
    from trajbench.evaluation.store_files import StoreReader
    from trajbench.registry import build_adapter

    if args.submission:
        return _score_submission(args)
    if args.partial:
        raise ValueError("--partial applies to --submission only (and is deprecated): use "
                         "--allow-partial")
    path = store_path(args.predictions)
    store = StoreReader(path)  # read chunk by chunk while scoring
    adapter = build_adapter(args.dataset, adapter_options(args))
    check_store_dataset(store.provenance.dataset, args.dataset,
                        adapter.data_format(Path(args.root), args.split or
                                            store.provenance.split), path)
    result = score_split(store, adapter, Path(args.root), args.split, args.protocol,
                         allow_partial=args.allow_partial, source=str(path),
                         progress=not args.no_progress, renormalize=args.renormalize)
    _write_json(args.json, result)
    print(score_summary(result))
    return 0


def check_store_dataset(stored: str, given: str, data_format: str, path: Path) -> None:
    """Refuse to score a store predicted on dataset `stored` against `--dataset given`, in one
    line; ``synthetic`` and the real format it writes (``av1`` / ``av2``, `data_format`) are
    the same data."""
    if stored == given:
        return
    pair = {stored, given}
    if "synthetic" in pair and (pair - {"synthetic"}) == {data_format}:
        return
    raise ValueError(f"{path}: predicted on dataset {stored!r}, scored with --dataset {given!r}; "
                     f"use --dataset {stored} (the ground truth must be the data it predicted)")


def _score_submission(args: argparse.Namespace) -> int:
    """``score --submission``: an AV2 parquet / AV1 h5 challenge file against ground truth."""
    import sys

    from trajbench.evaluation.scoring import score_summary
    from trajbench.submission.local import score_submission

    if not args.split:
        raise ValueError("--split is required with --submission (a submission file does not "
                         "record its split)")
    if args.partial:
        print("warning: --partial is deprecated; use --allow-partial", file=sys.stderr)
    result = score_submission(args.submission, args.dataset, Path(args.root), args.split,
                              adapter_options(args), args.protocol,
                              allow_partial=args.allow_partial or args.partial,
                              progress=not args.no_progress, renormalize=args.renormalize)
    _write_json(args.json, result)
    print(score_summary(result))
    return 0


def _write_json(path: str | None, result: dict) -> None:
    """Write `result` as strict JSON (no NaN / Infinity: null, listed under non_finite_values)."""
    if path:
        from trajbench.evaluation.results import dumps_strict
        from trajbench.io import atomic_write_text

        atomic_write_text(Path(path), dumps_strict(result, indent=1))
        print(f"wrote {path}")


def cmd_ensemble(args: argparse.Namespace) -> int:
    from trajbench.evaluation.ensemble_stores import ensemble_files
    from trajbench.evaluation.store_files import StoreReader

    paths = [store_path(p) for p in args.predictions]
    probs = "broken" if args.drop_non_finite else "raise"
    members = [StoreReader(p, non_finite_probs=probs) for p in paths]  # read chunk by chunk
    if len(members) < 2:
        raise ValueError("--predictions: an ensemble needs at least two prediction stores")
    out = store_path(args.out)
    _, prov, rows = ensemble_files(members, out, k=args.k, seed=args.seed,
                                   multi_world=args.multi_world,
                                   drop_non_finite=args.drop_non_finite,
                                   names=[str(p) for p in paths], progress=not args.no_progress,
                                   coordinates=args.store_coordinates)
    dropped = prov.extra.get("dropped_non_finite")
    note = ""
    if dropped is not None:
        where = (f"{dropped['scenarios']} scenario(s), {dropped['tracks']} track(s)"
                 if args.multi_world else f"{dropped['tracks']} track(s)")
        note = (f"; dropped {dropped['candidates']} non-finite candidate set(s) "
                f"({dropped['modes']} modes) in {where}")
    print(f"ensemble of {len(members)} stores ({rows} tracks{note}): {out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``eval``, ``score`` and ``ensemble`` to the ``trajbench`` parser."""
    p = sub.add_parser("eval", help="predict a split into a prediction store and score it")
    p.add_argument("--run", help="a training run folder (trajbench train --out)")
    p.add_argument("--checkpoint", default=_DEFAULTS.checkpoint,
                   help="best | last | a checkpoint path")
    p.add_argument("--predictor", help="a registry name (for predictors that need no training)")
    p.add_argument("--dataset")
    p.add_argument("--root", help="dataset root (default for --run: the run's own)")
    add_option_argument(p)
    add_set_argument(p)
    p.add_argument("--split", default=_DEFAULTS.split)
    p.add_argument("--limit", type=int, help="only the first N scenarios of the split")
    p.add_argument("--out", required=True,
                   help="output folder: predictions.parquet and metrics.json")
    p.add_argument("--tracks", choices=("scored", "focal", "all"), default=_DEFAULTS.tracks,
                   help="tracks kept in the store: scored (FOCAL and SCORED, what the "
                        "single-agent and multi-world protocols score; default), focal, or all "
                        "(every predicted agent, e.g. for plots or score --agents all)")
    p.add_argument("--store-coordinates", choices=("float32", "float64"),
                   default=_DEFAULTS.store_coordinates,
                   help="precision of the stored city-frame trajectories (default float32: "
                        "half the size; metrics are those of the stored values, as the "
                        "submission made from them holds them; float64 keeps the model's "
                        "output bit for bit)")
    p.add_argument("--cache", help="feature cache root (default: beside the run / output)")
    p.add_argument("--batch-size", type=int, default=_DEFAULTS.batch_size)
    add_device_argument(p)
    add_precision_argument(p, "the forward passes (recorded in the provenance and metrics)")
    p.add_argument("--threads", type=int)
    add_workers_argument(p)
    p.add_argument("--deterministic", action="store_true", help=DETERMINISTIC_HELP)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_eval, to_request=eval_request)

    p = sub.add_parser("score", help="metrics of a prediction store or a challenge submission "
                                     "against ground truth")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--predictions", help="a store (.parquet or its folder)")
    what.add_argument("--submission", help="an AV2 .parquet / AV1 .h5 challenge submission")
    p.add_argument("--allow-partial", action="store_true",
                   help="score the scenarios that the predictions and the split both hold and "
                        "list the missing / extra ids (default: any difference is an error)")
    p.add_argument("--partial", action="store_true",
                   help="deprecated alias of --allow-partial (--submission only)")
    p.add_argument("--dataset", required=True)
    p.add_argument("--root", required=True)
    p.add_argument("--split", help="default: the store's split (required with --submission)")
    add_option_argument(p)
    p.add_argument("--protocol", choices=("av1", "av2", "av2_multi"),
                   help="default: from the data format (av1, or av2 single-agent); for a "
                        "submission av1 for .h5, av2_multi when a scenario has several tracks")
    p.add_argument("--renormalize", action="store_true",
                   help="divide each forecast's probabilities by their sum before scoring "
                        "(av2 uses them as given and otherwise refuses sums off 1; av1 "
                        "renormalises the top-k anyway); recorded as 'renormalized'")
    p.add_argument("--json", help="also write the full result here")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_score)

    p = sub.add_parser("ensemble", help="K-means ensemble of prediction stores into a new store")
    p.add_argument("--predictions", nargs="+", required=True)
    p.add_argument("--out", required=True, help="output .parquet (or folder)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--k", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--multi-world", action="store_true",
                   help="cluster whole AV2 worlds (all scored tracks jointly)")
    p.add_argument("--store-coordinates", choices=("float32", "float64"), default="float32",
                   help="precision of the ensemble's stored trajectories (default float32)")
    p.add_argument("--drop-non-finite", action="store_true",
                   help="leave out a store's candidates for a track (its worlds of a scenario "
                        "with --multi-world) when they hold non-finite trajectories or "
                        "probabilities (default: refuse such stores)")
    p.set_defaults(func=cmd_ensemble)
