"""``trajbench stats A B [C ...]``: intervals of evaluated runs and of their differences, with
verdicts (argv → `trajbench.evaluation.stats_report.build_report`, then print / write)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from trajbench.cli.options import add_option_argument

DESCRIPTION = """\
Is the gap between two evaluated runs more than noise? Each input is an evaluation folder
(eval --out), a training run folder (its eval-<split>/metrics.json), a metrics.json, or a
prediction store (.parquet or its folder; scored like `trajbench score`, with --dataset and
--root). Join runs with commas for the seeds of one input (run_s0,run_s1,run_s2) and name an
input with LABEL= (dgfnet=run_s0,run_s1). Every later input is compared with every earlier one
(later minus earlier) by a paired bootstrap over the same scenarios."""

EPILOG = """\
examples:
  trajbench stats runs/dgfnet-s0/eval-val runs/retrained-s0/eval-val
  trajbench stats paper=runs/a-s0,runs/a-s1,runs/a-s2 mine=runs/b-s0,runs/b-s1,runs/b-s2 \\
      --json stats.json --published ablation.dgfnet
  trajbench stats cv.parquet dgfnet.parquet --dataset av2 --root data/av2 --split val"""


def _scorer(args: argparse.Namespace) -> Any:
    """What ``trajbench score`` does to one store (None without --dataset and --root)."""
    if not args.dataset or not args.root:
        return None
    from trajbench.cli.evaluate import check_store_dataset
    from trajbench.cli.options import adapter_options
    from trajbench.evaluation.scoring import score_split
    from trajbench.evaluation.store_files import StoreReader
    from trajbench.registry import build_adapter

    adapter = build_adapter(args.dataset, adapter_options(args))
    root = Path(args.root)

    def score(path: Path, split: str | None, protocol: str | None) -> dict[str, Any]:
        store = StoreReader(path)  # read chunk by chunk while scoring
        check_store_dataset(store.provenance.dataset, args.dataset,
                            adapter.data_format(root, split or store.provenance.split), path)
        return score_split(store, adapter, root, split, protocol, source=str(path),
                           progress=not args.no_progress)

    return score


def _published(key: str | None) -> tuple[str, dict[str, Any]] | None:
    if key is None:
        return None
    from trajbench.experiments.specs import load_published

    entries = load_published()
    if key not in entries:
        raise ValueError(f"--published: no entry {key!r} in leaderboards/published.toml "
                         f"(have {', '.join(sorted(entries))})")
    return key, dict(entries[key])


def cmd_stats(args: argparse.Namespace) -> int:
    from trajbench.evaluation.results import dumps_strict
    from trajbench.evaluation.statistics import LEVEL, RESAMPLES
    from trajbench.evaluation.stats_report import build_report
    from trajbench.io import atomic_write_text

    metrics = [m for text in args.metrics or [] for m in text.replace(",", " ").split()]
    report = build_report(args.inputs, metrics=metrics or None, protocol=args.protocol,
                          split=args.split, scorer=_scorer(args),
                          resamples=RESAMPLES if args.resamples is None else args.resamples,
                          seed=args.seed, level=LEVEL if args.level is None else args.level,
                          published=_published(args.published))
    print(report.text())
    if args.json:
        atomic_write_text(Path(args.json), dumps_strict(report.to_dict(), indent=1))
        print(f"wrote {args.json}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``stats`` to the ``trajbench`` parser."""
    p = sub.add_parser("stats", help="intervals and verdicts: is the gap between runs noise?",
                       description=DESCRIPTION, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("inputs", nargs="+", metavar="INPUT",
                   help="[LABEL=]PATH[,PATH...]: an evaluation folder, training run folder, "
                        "metrics.json or prediction store; comma-joined paths are the seeds "
                        "of one input")
    p.add_argument("--metrics", action="append", metavar="M[,M...]",
                   help="metrics to compare (default: brier_min_fde_k6, min_fde_k6, "
                        "min_ade_k6, miss_k6 where present; with --protocol av2_multi their "
                        "avg_* / actor_mr_k6 equivalents)")
    p.add_argument("--protocol", choices=("av1", "av2", "av2_multi"),
                   help="default: the headline protocol of the metrics files (all the same)")
    p.add_argument("--split", help="the split compared: picks a run folder's eval-<split> and "
                                   "the split stores are scored on (default: their own)")
    p.add_argument("--dataset", help="to score prediction stores: the dataset (registry name)")
    p.add_argument("--root", help="to score prediction stores: the dataset root")
    add_option_argument(p)
    p.add_argument("--resamples", type=int,
                   help="bootstrap resamples (default: statistics.RESAMPLES, 10,000)")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    p.add_argument("--level", type=float,
                   help="confidence level of every interval (default: statistics.LEVEL, 0.95)")
    p.add_argument("--json", help="also write every value, interval and verdict here")
    p.add_argument("--published", metavar="KEY",
                   help="a leaderboards/published.toml entry (e.g. ablation.dgfnet): say "
                        "whether each published number lies inside the input's interval")
    p.add_argument("--no-progress", action="store_true", help="no progress bar while scoring")
    p.set_defaults(func=cmd_stats)
