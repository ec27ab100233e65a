"""The ``submit`` and ``score-submission`` subcommands (see `trajbench.cli`).

``trajbench submit --predictions STORE --format av2|av1 [--multi-world] --out FILE
[--dataset D --root DIR --split S]`` validates a prediction store and writes the challenge file
(`trajbench.submission`); with ``--root`` the split's scenario list and scored tracks are
checked too. ``trajbench score-submission --submission FILE --dataset D --root DIR --split S``
scores a submission file locally with the official metrics.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _options(pairs: list[str]) -> dict:
    from trajbench.cli import _parse_options

    return _parse_options(pairs)


def cmd_submit(args: argparse.Namespace) -> int:
    from trajbench.cli.evaluate import store_path
    from trajbench.evaluation.store import PredictionStore
    from trajbench.registry import DATASETS
    from trajbench.submission import expected_tracks, write_submission

    source = store_path(args.predictions)
    store = PredictionStore.read(source)
    dataset = args.dataset or store.provenance.dataset
    split = args.split or store.provenance.split
    expected = None
    if args.root:
        adapter = DATASETS.get(dataset).build(**_options(args.option))
        expected = expected_tracks(adapter, Path(args.root), split, dataset=dataset,
                                   progress=not args.no_progress)
    else:
        print(f"note: without --root only the store itself is checked, not the {split} "
              f"split's scenario list and scored tracks")
    report = write_submission(store, args.out, args.format, args.multi_world, expected,
                              tie_break=args.break_ties, prob_edit=args.av1_prob_edit,
                              max_shown=args.max_problems, source=str(source))
    print(report.summary())
    return 0


def cmd_score_submission(args: argparse.Namespace) -> int:
    from trajbench.io import atomic_write_text
    from trajbench.submission.local import score_submission

    result = score_submission(args.submission, args.dataset, Path(args.root), args.split,
                              _options(args.option), args.protocol, args.partial,
                              progress=not args.no_progress)
    if args.json:
        atomic_write_text(Path(args.json), json.dumps(result, indent=1, default=float))
        print(f"wrote {args.json}")
    print(json.dumps({"protocol": result["protocol"], **result["metrics"]}, indent=1,
                     default=float))
    return 0


def add_score_submission_arguments(p: argparse.ArgumentParser, required: bool = True) -> None:
    """The ``score-submission`` options (also for wiring ``score --submission``)."""
    p.add_argument("--dataset", required=required)
    p.add_argument("--root", required=required, help="dataset root (holds the split folder)")
    p.add_argument("--split", required=required, help="the split the submission predicts")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--protocol", choices=("av1", "av2", "av2_multi"),
                   help="default: av1 for .h5, av2_multi when a scenario has several tracks, "
                        "else av2")
    p.add_argument("--partial", action="store_true",
                   help="score a submission that covers only part of the split")
    p.add_argument("--json", help="also write the full result here")
    p.add_argument("--no-progress", action="store_true")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``submit`` and ``score-submission`` to the ``trajbench`` parser."""
    p = sub.add_parser(
        "submit", help="write an AV2 parquet / AV1 h5 challenge submission from a store",
        description="Validate a prediction store (modes, horizon, NaN, probabilities; with "
                    "--root also missing scenarios and scored tracks) and write the challenge "
                    "file. Problems are listed by scenario and track.")
    p.add_argument("--predictions", required=True, help="a store (.parquet or its folder)")
    p.add_argument("--format", choices=("av2", "av1"), required=True)
    p.add_argument("--multi-world", action="store_true",
                   help="av2: every scored track, sharing the focal track's probabilities")
    p.add_argument("--out", required=True, help="output file (.parquet for av2, .h5 for av1)")
    p.add_argument("--dataset", help="registry name (default: the store's)")
    p.add_argument("--root", help="dataset root: check the split's scenarios and scored tracks")
    p.add_argument("--split", help="default: the store's split")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--break-ties", action="store_true",
                   help="av2: separate tied world probabilities by 1e-9 (av2's loader may "
                        "otherwise pair tied worlds differently across tracks)")
    p.add_argument("--av1-prob-edit", action="store_true",
                   help="av1: apply DGFNet's test-time probability post-editing (reference "
                        "section 6.1); off by default")
    p.add_argument("--max-problems", type=int, default=10, help="problems listed in full")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_submit)

    p = sub.add_parser("score-submission", help="official metrics of a submission file",
                       description="Read an AV2 parquet or AV1 h5 submission, load the split's "
                                   "ground truth and report the official metrics.")
    p.add_argument("--submission", required=True, help="the .parquet / .h5 file")
    add_score_submission_arguments(p)
    p.set_defaults(func=cmd_score_submission)
