"""``trajbench train``: argv ↔ `TrainRequest`, then `trajbench.engine.train`."""

from __future__ import annotations

import argparse
from pathlib import Path

from trajbench.cli.options import (
    add_option_argument,
    add_set_argument,
    format_assignments,
    format_floats,
    parse_assignments,
    parse_floats,
)
from trajbench.engine.requests import (
    DEVICE_CHOICES,
    MIRROR_MODES,
    PRECISIONS,
    VAL_SCHEDULES,
    TrainRequest,
)

TRAIN_EPILOG = """\
examples:
  trajbench train --predictor dgfnet --dataset av1 --root data/av1 \\
      --option map_dir=data/av1/map_files --seed 42 --out runs/dgfnet-s42
  torchrun --nproc_per_node 4 -m trajbench train ... --batch-size 16   (global batch, 4 per GPU)

outputs in RUN_DIR: config.json (spec + run id), log.jsonl (per step and per epoch), last.pt,
best.pt (lowest finite val brier-minFDE, K=6), epoch_XXX.pt (20/40/60/80 %), val_last.json /
val_best.json (per-scenario focal metrics), metrics.json and DONE. The JSON files are strict: a
non-finite value is null, listed under non_finite_values; an epoch whose val brier-minFDE is not
finite is never best (listed under non_finite_epochs in metrics.json). Re-running the same
command resumes an interrupted run from last.pt (or, when last.pt is damaged, from the newest
checkpoint that loads, and says which) and does nothing for a finished one. Epochs are numbered
from 0 in every file.
"""

_DEFAULTS = TrainRequest(predictor="", dataset="", root=Path(), seed=0, out=Path())


def train_request(args: argparse.Namespace) -> TrainRequest:
    """The `TrainRequest` of parsed ``trajbench train`` arguments."""
    return TrainRequest(
        predictor=args.predictor, dataset=args.dataset, root=Path(args.root), seed=args.seed,
        out=Path(args.out), options=parse_assignments(args.option, "--option"),
        overrides=parse_assignments(args.set, "--set"), epochs=args.epochs,
        batch_size=args.batch_size, lr_milestones=parse_floats(args.lr_milestones),
        lr_values=parse_floats(args.lr_values),
        mirror=None if args.mirror == "none" else args.mirror, val_schedule=args.val_schedule,
        precision=args.precision, limit_train=args.limit_train, limit_val=args.limit_val,
        workdir=Path(args.workdir) if args.workdir else None,
        cache=Path(args.cache) if args.cache else None, device=args.device,
        threads=args.threads, workers=args.workers, deterministic=args.deterministic,
        keep_milestones=not args.no_milestones, force=args.force,
        progress=not args.no_progress)


def train_argv(request: TrainRequest) -> list[str]:
    """``trajbench train`` arguments of `request` (the inverse of `train_request`); options at
    their defaults are left out."""
    r, d = request, _DEFAULTS
    argv = ["train", "--predictor", r.predictor, "--dataset", r.dataset, "--root", str(r.root),
            "--seed", str(r.seed), "--out", str(r.out)]
    argv += format_assignments("--option", r.options) + format_assignments("--set", r.overrides)
    for flag, value, default in (("--epochs", r.epochs, d.epochs),
                                 ("--batch-size", r.batch_size, d.batch_size),
                                 ("--val-schedule", r.val_schedule, d.val_schedule),
                                 ("--precision", r.precision, d.precision),
                                 ("--limit-train", r.limit_train, None),
                                 ("--limit-val", r.limit_val, None),
                                 ("--workdir", r.workdir, None), ("--cache", r.cache, None),
                                 ("--device", r.device, d.device),
                                 ("--threads", r.threads, None),
                                 ("--workers", r.workers, d.workers)):
        if value != default:
            argv += [flag, str(value)]
    if r.lr_milestones is not None:
        argv += ["--lr-milestones", format_floats(r.lr_milestones)]
    if r.lr_values is not None:
        argv += ["--lr-values", format_floats(r.lr_values)]
    if r.mirror != d.mirror:
        argv += ["--mirror", r.mirror or "none"]
    argv += [flag for flag, on in (("--deterministic", r.deterministic),
                                   ("--no-milestones", not r.keep_milestones),
                                   ("--force", r.force), ("--no-progress", not r.progress)) if on]
    return argv


def cmd_train(args: argparse.Namespace) -> int:
    from trajbench.engine import train
    from trajbench.evaluation.results import dumps_strict

    result = train(train_request(args))
    if not result.is_main:
        return 0
    m = result.metrics
    state = "already finished, nothing to do" if result.skipped else \
        f"finished in {result.seconds:.1f} s"
    print(f"run {result.run_id} ({state}): {result.run_dir}")
    if m.get("best"):
        best = m["best"]
        print(f"  best epoch {m['best_epoch']} of 0-{m['epochs'] - 1} (numbered from 0, as in "
              f"metrics.json and log.jsonl): brier-minFDE(6) {best['brier_min_fde_k6']:.4f}"
              f"  minFDE(6) {best['min_fde_k6']:.4f}  minADE(6) {best['min_ade_k6']:.4f}"
              f"  MR(6) {best['miss_k6']:.4f}  (n={best['n']})")
    else:
        print(f"  no best epoch: no eligible epoch had a finite val {m.get('best_metric')}")
    if m.get("non_finite_epochs"):
        print(f"  val {m.get('best_metric')} not finite at epoch(s) "
              f"{', '.join(map(str, m['non_finite_epochs']))} (never best; null in the JSON "
              "files, listed under non_finite_values)")
    if not result.skipped:
        best_pt = "best.pt, " if m.get("best") else ""
        print(f"  wrote {result.run_dir / 'config.json'}, log.jsonl, last.pt, {best_pt}"
              "metrics.json")
    if args.json:
        print(dumps_strict({k: v for k, v in m.items() if k != "history"}, indent=2))
    return 0


def add_precision_argument(p: argparse.ArgumentParser, what: str,
                           default: str | None = "fp32") -> None:
    """``--precision fp32|tf32|bf16|auto`` (shared by train, eval, reproduce and compare);
    `default` None leaves the choice to the caller (reproduce: the scale's) and says so in the
    help."""
    said = "fp32 (default)" if default == "fp32" else "fp32"
    p.add_argument("--precision", choices=PRECISIONS, default=default,
                   help=f"numeric precision of {what}: {said}: strict float32 (TF32 off on "
                        "CUDA); tf32: TF32 matmuls and cuDNN convolutions on CUDA (Ampere and "
                        "newer), exactly fp32 on a CPU; bf16: bfloat16 autocast with fp32 "
                        "weights, for CUDA and CPUs with AMX-BF16 / AVX512-BF16 (elsewhere it "
                        "warns and runs much slower); auto: bf16 where it pays (CUDA of compute "
                        "capability 8.0 or newer, CPUs with AMX-BF16), else fp32, decided on "
                        "the machine that runs the job")


#: ``--device`` help, shared by every command that computes
DEVICE_HELP = (f"{' | '.join(DEVICE_CHOICES)}: auto (default) is cuda:LOCAL_RANK when CUDA is "
               "available, else cpu; cuda is cuda:LOCAL_RANK (one GPU per torchrun rank); "
               "cuda:N one GPU of a single process (refused under torchrun)")
#: ``--workers`` help (train, eval, reproduce, compare)
WORKERS_HELP = ("DataLoader worker processes (default: min(8, CPUs - 1) on CUDA, 0 on CPU; 0 "
                "loads in the main process)")
#: ``--deterministic`` help (train, eval)
DETERMINISTIC_HELP = ("torch's deterministic algorithms (cuDNN deterministic, no benchmark, "
                      "CUBLAS_WORKSPACE_CONFIG=:4096:8): same results run to run on CUDA, at a "
                      "cost: index_add / scatter backward run slower and ops without a "
                      "deterministic kernel raise an error; on the CPU trajbench is already "
                      "bit-deterministic at a fixed --threads (where exact resume holds). Not "
                      "part of the run id")


def add_device_argument(p: argparse.ArgumentParser) -> None:
    """``--device auto|cpu|cuda|cuda:N`` (default auto; checked by the request and by
    `trajbench.engine.distributed.pick_device`, so a bad name is one error line)."""
    p.add_argument("--device", default="auto", metavar="|".join(DEVICE_CHOICES),
                   help=DEVICE_HELP)


def add_workers_argument(p: argparse.ArgumentParser) -> None:
    """``--workers N`` (default None: the device's default)."""
    p.add_argument("--workers", type=int, default=None, metavar="N", help=WORKERS_HELP)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train", help="train a predictor (reference recipe; resumable; torchrun for DDP)",
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=TRAIN_EPILOG,
        description="Train a registered predictor on a dataset with the DGFNet recipe: Adam, "
                    "polyline LR per epoch, batch 16 (shuffle, drop_last), mirror augmentation, "
                    "validation on the focal agent, best checkpoint by val brier-minFDE (K=6). "
                    "The train and val splits under --root are preprocessed (cached, shared "
                    "by runs of the same workdir) first.")
    p.add_argument("--predictor", required=True, help="registry name, e.g. dgfnet, lanegcn")
    p.add_argument("--dataset", required=True, help="registry name: av1, av2, synthetic, ...")
    p.add_argument("--root", required=True, help="dataset root with train/ and val/")
    add_option_argument(p)
    add_set_argument(p)
    p.add_argument("--seed", type=int, required=True, help="base seed (the reference uses 42)")
    p.add_argument("--out", required=True, metavar="RUN_DIR", help="run folder")
    p.add_argument("--epochs", type=int, default=_DEFAULTS.epochs)
    p.add_argument("--batch-size", type=int, default=_DEFAULTS.batch_size,
                   help="global batch (per rank: batch / world size)")
    p.add_argument("--lr-milestones", default=None, metavar="E0,E1,...",
                   help="polyline LR milestones in epochs (default 0,5,35,40)")
    p.add_argument("--lr-values", default=None, metavar="V0,V1,...",
                   help="polyline LR values (default 5e-5,5e-4,3e-4,1e-4)")
    p.add_argument("--mirror", choices=(*MIRROR_MODES, "none"), default=_DEFAULTS.mirror,
                   help="mirror augmentation (default: fixed, the corrected version)")
    p.add_argument("--val-schedule", choices=VAL_SCHEDULES, default=_DEFAULTS.val_schedule,
                   help="every epoch; reference: every 2 epochs and every epoch from 25, best "
                        "from 25; auto: every for runs under 50 epochs, else reference")
    add_precision_argument(p, "training (part of the run id when not fp32)")
    p.add_argument("--limit-train", type=int, default=None, help="first N train scenarios")
    p.add_argument("--limit-val", type=int, default=None, help="first N val scenarios")
    p.add_argument("--workdir", default=None, help="shared folder (default: RUN_DIR's parent)")
    p.add_argument("--cache", default=None, help="feature cache root (default: WORKDIR/cache)")
    add_device_argument(p)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    add_workers_argument(p)
    p.add_argument("--deterministic", action="store_true", help=DETERMINISTIC_HELP)
    p.add_argument("--no-milestones", action="store_true", help="no epoch_XXX.pt copies")
    p.add_argument("--force", action="store_true",
                   help="discard RUN_DIR if it holds a different run instead of refusing")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--json", action="store_true", help="also print metrics.json")
    p.set_defaults(func=cmd_train, to_request=train_request)
