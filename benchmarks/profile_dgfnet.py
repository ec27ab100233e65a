"""Where a DGFNet training step spends its CPU time: per op and per module (torch.profiler).

Usage: ``python benchmarks/profile_dgfnet.py [--precision fp32|bf16] [--threads 2] [--steps 2]
[--rows 25] [--by-shape] [--out TABLE.txt]``.

Runs ``--steps`` training steps (forward, loss, backward, Adam) on the 16 reference scene sizes of
`benchmarks/dgfnet_speed.py` (or, ``--workload fwd_b1``, eval-mode forwards of its batch-1 scene)
after `WARMUP_RUNS` (two) warm-up steps and prints two tables: CPU time by op
(``--by-shape`` splits it by input shape) and by top-level module, each module's forward wrapped
in a ``record_function`` (its backward is not attributed to the module: autograd runs it
outside the forward's scope, so the per-module table is forward time).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile, record_function

from trajbench.precision import autocast, cpu_info, resolve, upcast
from trajbench.predictors.dgfnet import DGFNet, DGFNetConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "support"))
from dgfnet_speed import SIZE_B1, SIZES_B16, WARMUP_RUNS  # noqa: E402
from dgfnet_synthetic import random_batch  # noqa: E402

#: the modules whose forward time is reported (attribute names of `DGFNet`)
MODULES = (
    "actor_net_ac",
    "lane_net_ac",
    "ac_am_fusion",
    "actor_net_sc",
    "lane_net_sc",
    "interaction_module_sc_am",
    "trajectory_decoder_fe",
    "rft_encoder",
    "interaction_module_af",
    "interaction_module_al",
    "trajectory_decoder_final",
)


def _wrap_modules(model: DGFNet) -> None:
    """Wrap each of `MODULES`' forward in a ``record_function`` named after it."""
    for name in MODULES:
        module = getattr(model, name, None)
        if module is None:
            continue
        forward = module.forward

        def timed(*args, _forward=forward, _name=name, **kwargs):
            with record_function(f"module::{_name}"):
                return _forward(*args, **kwargs)

        module.forward = timed


def main(argv: list[str] | None = None) -> str:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--rows", type=int, default=25)
    parser.add_argument("--by-shape", action="store_true")
    parser.add_argument("--out", help="also write the tables to this file")
    parser.add_argument("--workload", choices=("train_step_b16", "fwd_b1"),
                        default="train_step_b16",
                        help="fwd_b1: eval-mode forward of the one 15 x 123 scene instead")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    precision = resolve(args.precision, "cpu")
    model = DGFNet(DGFNetConfig())
    _wrap_modules(model)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)

    def forward_b1() -> None:
        with torch.no_grad(), autocast(precision, "cpu"):
            model(batch)

    def train_step() -> None:
        with autocast(precision, "cpu"):
            forecast = model(batch)
        with record_function("loss"):
            loss = model.loss(upcast(forecast), batch)["loss"]
        opt.zero_grad(set_to_none=True)
        with record_function("backward"):
            loss.backward()
        with record_function("adam"):
            opt.step()

    if args.workload == "fwd_b1":
        model.eval()
        batch, step = random_batch(SIZE_B1, seed=0), forward_b1
    else:
        model.train()
        batch, step = random_batch(SIZES_B16, seed=1), train_step
    for _ in range(WARMUP_RUNS):  # the first steps pay for allocator growth and kernel setup
        step()
    with profile(activities=[ProfilerActivity.CPU], record_shapes=args.by_shape) as prof:
        for _ in range(args.steps):
            step()
    averages = prof.key_averages()
    events = prof.key_averages(group_by_input_shape=True) if args.by_shape else averages
    ops = events.table(sort_by="self_cpu_time_total", row_limit=args.rows)
    scopes = [e for e in averages if e.key.startswith("module::")
              or e.key in ("loss", "backward", "adam")]
    scopes.sort(key=lambda e: -e.cpu_time_total)
    total = sum(e.cpu_time_total for e in scopes)
    lines = [f"{'scope':40s} {'ms/step':>10s} {'share':>7s}"]
    for e in scopes:
        ms = e.cpu_time_total / 1e3 / args.steps
        lines.append(f"{e.key:40s} {ms:10.1f} {e.cpu_time_total / total:7.1%}")
    info = cpu_info()
    what = ("training steps, batch 16 (the reference sizes)" if args.workload == "train_step_b16"
            else "eval-mode forwards of one 15 x 123 scene")
    header = (f"# {args.steps} {what}, {precision}, "
              f"{args.threads} threads, CPU {info.model} ({info.capability}), torch "
              f"{torch.__version__}")
    text = "\n".join([header, "", "## by scope (forward per module; backward, loss, adam)",
                      *lines, "", "## by op (self CPU time)", ops])
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return text


if __name__ == "__main__":
    main()
