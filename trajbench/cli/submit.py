"""The ``submit`` subcommand (see `trajbench.cli`).

``trajbench submit --predictions STORE --format av2|av1 [--multi-world] --out FILE
[--dataset D --root DIR --split S]`` validates a prediction store and writes the challenge file
(`trajbench.submission`); with ``--root`` the split's scenario list and scored tracks are
checked too. ``trajbench score --submission FILE --dataset D --root DIR --split S`` scores a
submission file locally with the official metrics (`trajbench.cli.evaluate`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from trajbench.cli.options import adapter_options, store_path


def cmd_submit(args: argparse.Namespace) -> int:
    from trajbench.evaluation.store_files import StoreReader
    from trajbench.registry import build_adapter
    from trajbench.submission import expected_tracks, write_submission

    source = store_path(args.predictions)
    store = StoreReader(source)  # read chunk by chunk while writing
    dataset = args.dataset or store.provenance.dataset
    split = args.split or store.provenance.split
    expected = None
    if args.root:
        adapter = build_adapter(dataset, adapter_options(args))
        expected = expected_tracks(adapter, Path(args.root), split, dataset=dataset,
                                   progress=not args.no_progress)
    else:
        print(f"note: without --root only the store itself is checked, not the {split} "
              f"split's scenario list and scored tracks")
    report = write_submission(store, args.out, args.format, args.multi_world, expected,
                              tie_break=args.break_ties, prob_edit=args.av1_prob_edit,
                              max_shown=args.max_problems, source=str(source),
                              renormalize=args.renormalize, progress=not args.no_progress)
    print(report.summary())
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``submit`` to the ``trajbench`` parser."""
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
    p.add_argument("--renormalize", action="store_true",
                   help="divide every submitted probability vector by its sum (default: they "
                        "must sum to 1)")
    p.add_argument("--max-problems", type=int, default=10, help="problems listed in full")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_submit)
