"""``trajbench reproduce`` and ``trajbench compare``: argv → `ReproduceSetup` and a launcher."""

from __future__ import annotations

import argparse
from pathlib import Path

from trajbench.cli.options import add_option_argument, parse_assignments
from trajbench.cli.train import add_device_argument, add_precision_argument, add_workers_argument


def _setup(args: argparse.Namespace):
    """The `ReproduceSetup` of the options shared by ``reproduce`` and ``compare``."""
    from trajbench.experiments.reproduce import ReproduceSetup
    from trajbench.experiments.specs import SCALES

    scale = SCALES[args.scale].with_(
        epochs=args.epochs, batch_size=args.batch_size, synthetic_train=args.train_scenes,
        synthetic_val=args.val_scenes,
    )
    return ReproduceSetup(
        dataset=args.dataset, root=Path(args.root) if args.root else None,
        options=parse_assignments(args.option, "--option"), scale=scale, seeds=args.seeds,
        workdir=Path(args.workdir), results=Path(args.results) if args.results else None,
        progress=not args.no_progress, precision=args.precision, device=args.device,
        workers=args.workers, resamples=args.resamples, bootstrap_seed=args.bootstrap_seed,
    )


def _launcher(args: argparse.Namespace):
    from trajbench.experiments.launchers import make_launcher

    options = parse_assignments(args.launcher_option, "--launcher-option")
    if args.no_wait and args.launcher != "submitit":
        raise ValueError("--no-wait applies to --launcher submitit only")
    return make_launcher(args.launcher, Path(args.workdir), options, wait=not args.no_wait)


def _print_plan(requests: list, assumption: str | None = None) -> int:
    """One command per request; what planning assumed about the target first, as a shell
    comment (so that the output still runs as a script)."""
    from trajbench.cli.requests import command_line

    lines = [command_line(r) for r in requests]
    if assumption:
        print(f"# assumption: {assumption}")
    print("\n".join(lines) if lines else "# every run of this table is finished")
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from trajbench.experiments.kinds import KINDS
    from trajbench.experiments.reproduce import pending_requests, reproduce
    from trajbench.experiments.specs import list_tables, load_table

    if args.list:
        for name in list_tables():
            spec = load_table(name)
            print(f"{name:<13} {spec.title} [{len(spec.rows)} rows, {spec.seeds} seed(s), "
                  f"{KINDS[spec.kind].describe(spec)}; split {spec.split}]")
        return 0
    setup = _setup(args)
    if args.plan or args.launcher == "plan":
        return _print_plan(pending_requests(load_table(args.table), setup), setup.assumption)
    launcher = None if args.aggregate else _launcher(args)
    _, md, _ = reproduce(args.table, setup, aggregate_only=args.aggregate, launcher=launcher)
    print(md.read_text())
    return 0


def cmd_compare(args: argparse.Namespace) -> int:
    from trajbench.experiments.compare import compare, compare_spec, verdict_summary
    from trajbench.experiments.reproduce import pending_requests

    setup = _setup(args)
    spec = compare_spec(args.predictors, with_defaults=not args.no_defaults,
                        reference=args.reference)  # refuses an unknown --reference first
    if args.plan or args.launcher == "plan":
        return _print_plan(pending_requests(spec, setup), setup.assumption)
    launcher = None if args.aggregate else _launcher(args)
    result, md, _ = compare(args.predictors, setup, with_defaults=not args.no_defaults,
                            launcher=launcher, aggregate_only=args.aggregate,
                            reference=args.reference)
    print(md.read_text())
    print(verdict_summary(result))
    return 0


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataset", default="synthetic")
    p.add_argument("--root", help="dataset root (synthetic: generated under --workdir)")
    add_option_argument(p)
    p.add_argument("--scale", default="smoke", choices=("smoke", "small", "paper"))
    p.add_argument("--seeds", type=int, help="seeds per learned row (default: the table's)")
    p.add_argument("--workdir", default="trajbench-work", help="runs, caches and data")
    p.add_argument("--results", help="results folder (default: WORKDIR/results)")
    p.add_argument("--epochs", type=int, help="override the scale's epochs")
    p.add_argument("--batch-size", type=int, help="override the scale's batch size")
    p.add_argument("--train-scenes", type=int, help="override the synthetic train size")
    p.add_argument("--val-scenes", type=int, help="override the synthetic val size")
    add_precision_argument(p, "every training run and evaluation (default: the scale's: auto "
                              "for smoke and small, fp32 for paper; the jobs carry it as asked "
                              "and each resolves auto where it runs, while the run ids and "
                              "folders are planned with what it resolves to on --device (a "
                              "CUDA device this host lacks: bf16, said in the plan); a tf32 or "
                              "bf16 run has its own run id, and its own results file where "
                              "the scale's precision is planned to another one; the header "
                              "states what ran)", default=None)
    add_device_argument(p)
    add_workers_argument(p)
    p.add_argument("--plan", action="store_true",
                   help="print one shell command per pending run instead of running "
                        "(same as --launcher plan)")
    p.add_argument("--aggregate", action="store_true",
                   help="only build the table from the runs that are finished")
    p.add_argument("--launcher", choices=("local", "plan", "submitit"), default="local",
                   help="local: in this process (default); plan: print the commands; "
                        "submitit: one cluster job per pending run (SLURM, or cluster=local)")
    p.add_argument("--launcher-option", action="append", default=[], metavar="KEY=VALUE",
                   help="submitit: cluster=slurm|local|debug, partition=..., gpus_per_node=..., "
                        "timeout_min=..., cpus_per_task=..., mem_gb=...")
    p.add_argument("--no-wait", action="store_true",
                   help="submitit: return once submitted; build the table later with "
                        "--aggregate")
    p.add_argument("--resamples", type=int, default=10_000,
                   help="bootstrap resamples of the intervals (default 10,000)")
    p.add_argument("--bootstrap-seed", type=int, default=0,
                   help="seed of the bootstrap resamples (default 0; written to the results)")
    p.add_argument("--no-progress", action="store_true")


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``reproduce`` and ``compare`` to the ``trajbench`` parser."""
    p = sub.add_parser(
        "reproduce", help="train and evaluate every row of a paper table, write the table",
        description="Runs every pending job of TABLE (resumable), then writes "
                    "WORKDIR/results/<table>-<dataset>-<scale>.md and .json. With no "
                    "arguments: the ablation table on the synthetic default at smoke scale.")
    p.add_argument("table", nargs="?", default="ablation")
    p.add_argument("--list", action="store_true", help="list the tables and what each needs")
    _add_run_options(p)
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser(
        "compare", help="your predictors beside DGFNet and the baselines (same protocol)",
        description="Trains and evaluates every predictor (resumable), then writes "
                    "WORKDIR/results/compare-<dataset>-<scale>.md and .json: accuracy, "
                    "parameters, batch-1 latency, and breakdowns by difficulty.")
    p.add_argument("--predictors", nargs="+", required=True, help="registry names")
    p.add_argument("--no-defaults", action="store_true",
                   help="do not add constant_velocity, lanegcn and dgfnet")
    p.add_argument("--reference", metavar="ROW",
                   help="the predictor every other row is compared with (Δ, 95 %% interval, "
                        "verdict); default dgfnet when compared, else the first predictor")
    _add_run_options(p)
    p.set_defaults(func=cmd_compare)
