"""The ``closed-loop`` subcommand (see `trajbench.cli` and `trajbench.sim`).

``trajbench closed-loop --predictor NAME [--run RUN_DIR] --dataset NAME --root DIR --out DIR``
runs every scenario of a split in the closed-loop environment with a predict-and-commit policy
(or, with ``--log-replay``, the logged futures: the environment check) and writes
``OUT/closed_loop.json`` (per scenario and aggregated) plus ``OUT/scenarios/`` (one JSON per
finished scenario: a re-run with the same settings resumes), and prints a table.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from trajbench.cli.options import parse_assignments
from trajbench.cli.train import add_device_argument

TABLE_COLUMNS = (("ADE", "ade"), ("FDE", "fde"), ("coll", "collision_rate"),
                 ("coll<1m", "collision_rate_distance"), ("log coll", "log_collision_rate"),
                 ("offroad", "offroad_rate"), ("log offroad", "log_offroad_rate"))
JSD_COLUMNS = (("JSD speed", "speed"), ("JSD acc", "accel"), ("JSD jerk", "jerk"),
               ("JSD yaw", "yaw_rate"))
#: at most this many per-scenario rows are printed (all are in the JSON)
MAX_ROWS = 30


def _fmt(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def format_table(result: dict[str, Any]) -> str:
    """The per-scenario rows (up to `MAX_ROWS`) and the aggregate, as a tabulate table."""
    from tabulate import tabulate

    def row(name: str, r: dict[str, Any]) -> list[str]:
        return ([name, str(r["num_agents"])] + [_fmt(r[k]) for _, k in TABLE_COLUMNS]
                + [_fmt(r["jsd"][k]) for _, k in JSD_COLUMNS])

    scenarios = result["scenarios"]
    rows = [row(r["scenario_id"], r) for r in scenarios[:MAX_ROWS]]
    if len(scenarios) > MAX_ROWS:
        rows.append([f"... {len(scenarios) - MAX_ROWS} more"] + [""] * (len(rows[0]) - 1))
    if scenarios:
        rows.append(row(f"all ({len(scenarios)})", result["aggregate"]))
    headers = ["scenario", "agents"] + [h for h, _ in TABLE_COLUMNS] + [h for h, _ in JSD_COLUMNS]
    return tabulate(rows, headers=headers, tablefmt="github")


def _policy(args: argparse.Namespace) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """(policy, description for the JSON, dataset settings from a run or {})."""
    from trajbench.sim.policy import LogReplayPolicy, PredictAndCommitPolicy

    if args.log_replay:
        return LogReplayPolicy(), {"policy": "log_replay"}, {}
    from trajbench.engine.distributed import env_world, pick_device

    device = pick_device(args.device, env_world()[2])
    if args.run:
        from trajbench.engine.runs import load_model

        model, info = load_model(args.run, args.checkpoint, device=device)
        spec = info.spec
        if args.predictor and args.predictor != spec.predictor:
            raise ValueError(f"--run {args.run} is a {spec.predictor} run, not "
                             f"{args.predictor}")
        described = {"policy": "predict_and_commit", "predictor": spec.predictor,
                     "run_id": info.run_id, "checkpoint": str(info.checkpoint),
                     "epoch": info.epoch}
        data = {"dataset": spec.dataset, "root": spec.root, "options": spec.options}
    else:
        if not args.predictor:
            raise ValueError("closed-loop needs --predictor NAME, --run RUN_DIR or "
                             "--log-replay")
        from trajbench.registry import PREDICTORS

        overrides = parse_assignments(args.set, "--set")
        model = PREDICTORS.get(args.predictor).build(**overrides)
        if any(p.requires_grad for p in model.parameters()):
            print(f"note: {args.predictor} runs with untrained (random) weights; pass --run")
        described = {"policy": "predict_and_commit", "predictor": args.predictor,
                     "overrides": overrides}
        data = {}
    described["replan"] = args.replan
    return PredictAndCommitPolicy(model, args.replan, device=device), described, data


def cmd_closed_loop(args: argparse.Namespace) -> int:
    import torch

    from trajbench.evaluation.results import dumps_strict
    from trajbench.io import atomic_write_text, stable_digest
    from trajbench.registry import build_adapter
    from trajbench.sim.env import SimConfig
    from trajbench.sim.rollout import closed_loop

    if args.threads:
        torch.set_num_threads(args.threads)
    policy, described, data = _policy(args)
    dataset = args.dataset or data.get("dataset")
    root = args.root or data.get("root")
    if not (dataset and root):
        raise ValueError("closed-loop needs --dataset and --root (or a --run)")
    options = {**data.get("options", {}), **parse_assignments(args.option, "--option")}
    adapter = build_adapter(dataset, options)
    config = SimConfig(history_steps=args.history, controlled=args.controlled,
                       collision=args.collision)
    settings = {"dataset": dataset, "root": str(root), "split": args.split, "options": options,
                **described}
    tag = stable_digest([settings, repr(config)])
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def report(failure: dict[str, str]) -> None:
        print(f"skipped {failure['file']}: {failure['reason']}", file=sys.stderr)

    result = closed_loop(adapter, root, args.split, policy, config, limit=args.limit,
                         done_dir=out / "scenarios", tag=tag, progress=not args.no_progress,
                         on_failure=report)
    result = {"settings": settings, "tag": tag, **result}
    for r in result["scenarios"]:
        r.pop("histograms", None)
    path = out / "closed_loop.json"
    atomic_write_text(path, dumps_strict(result, indent=1))  # no NaN / Infinity tokens
    print(format_table(result))
    if result["failures"]:
        print(f"{len(result['failures'])} scenario(s) skipped (listed in the JSON)")
    print(f"closed-loop results: {path}")
    return 0 if result["scenarios"] else 1


def register(sub: argparse._SubParsersAction) -> None:
    """Add ``closed-loop`` to the ``trajbench`` parser."""
    p = sub.add_parser(
        "closed-loop", help="closed-loop simulation of a predictor: collisions, off-road, realism",
        description="Replays each scenario with its focal and scored agents (AV1: the AGENT) "
                    "driven by a predict-and-commit policy (forecast every --replan steps, "
                    "commit the most probable mode's first steps); everyone else replays the "
                    "log. Reports ADE/FDE to the log, induced collision and off-road rates and "
                    "the Jensen-Shannon divergence of speed, acceleration, jerk and yaw rate "
                    "against the log. --log-replay drives the agents along their logs instead "
                    "(every induced rate and divergence must be 0).")
    p.add_argument("--predictor", help="a registry name (with --run: checked against the run)")
    p.add_argument("--run", help="a training run folder (trajbench train --out)")
    p.add_argument("--checkpoint", default="best", help="best | last | a checkpoint path")
    p.add_argument("--log-replay", action="store_true",
                   help="replay the logged futures instead of a predictor (the env check)")
    p.add_argument("--dataset", help="dataset name (default for --run: the run's)")
    p.add_argument("--root", help="dataset root (default for --run: the run's)")
    p.add_argument("--split", default="val")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="dataset adapter option")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="predictor config override (without --run)")
    p.add_argument("--limit", type=int, help="only the first N scenarios of the split")
    p.add_argument("--replan", type=int, default=10,
                   help="time steps committed per forecast (default 10)")
    p.add_argument("--history", type=int, default=10, help="observation length of the env")
    p.add_argument("--controlled", default="scored", choices=("scored", "focal"),
                   help="agents: focal and scored tracks (default) or the focal only")
    p.add_argument("--collision", default="box", choices=("box", "distance"),
                   help="collision test used by the env's per-step infos (both are reported)")
    p.add_argument("--out", required=True, help="output folder")
    add_device_argument(p)
    p.add_argument("--threads", type=int)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_closed_loop)
