"""Does ``torch.compile`` of DGFNet's fusion pair work pay? Eager against compiled, one run.

Usage: ``python benchmarks/fusion_compile.py --json OUT.json [--threads 2] [--repeats 5]
[--device cpu|cuda] [--mode default|max-autotune-no-cudagraphs]``.

The compiled unit is `FusionLayer._tile` (the per-pair memory, edge update and attention of one
query tile: every FLOP of the fusion transformer that scales with pairs), compiled with
``dynamic=True`` since the tile shapes change with the size classes of every batch; the rest of
DGFNet, including the size classes' single host read, stays eager. Timed on the batch-16
reference scene sizes of `dgfnet_speed` (train step: forward, loss, backward, Adam; and a
batch-16 eval forward), eager and compiled taking turns after warm-up runs that include the
compilation (its wall time is reported apart, as ``compile_s``), with the outputs' largest
difference as a check that the compiled code computes the same function. The JSON records the
CPU (model, torch capability, flags), torch version, threads and git revision.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

from trajbench.precision import cpu_info
from trajbench.predictors.dgfnet import DGFNet, DGFNetConfig
from trajbench.predictors.dgfnet.fusion import FusionLayer
from trajbench.revision import git_revision

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "support"))
from dgfnet_speed import SIZES_B16  # noqa: E402
from dgfnet_synthetic import random_batch  # noqa: E402


def build(device: torch.device, compiled: bool, mode: str) -> DGFNet:
    """The reference-size DGFNet (seed 0); with `compiled`, every fusion layer's ``_tile``
    replaced by its ``torch.compile`` (dynamic shapes)."""
    torch.manual_seed(0)
    model = DGFNet(DGFNetConfig()).to(device)
    if compiled:
        # one compiled graph per layer (the guards differ on `self`): lift dynamo's limit of 8
        # recompilations of one code object, else the later layers would silently run eager
        torch._dynamo.config.recompile_limit = 64
        for layer in model.modules():
            if isinstance(layer, FusionLayer):
                layer._tile = torch.compile(layer._tile, dynamic=True, mode=mode)  # type: ignore[method-assign]
    return model


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", required=True, help="output JSON file")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--repeats", type=int, default=5, help="timed runs of each variant")
    p.add_argument("--warmup", type=int, default=2, help="untimed runs (compilation included)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    p.add_argument("--mode", default="default", help="torch.compile mode")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    batch = random_batch(SIZES_B16, seed=0).to(device)
    models = {"eager": build(device, False, args.mode), "compiled": build(device, True, args.mode)}
    optimizers = {k: torch.optim.Adam(m.parameters(), lr=1e-4) for k, m in models.items()}

    def train_step(name: str) -> None:
        model, opt = models[name], optimizers[name]
        model.train()
        loss = model.loss(model(batch), batch)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def forward(name: str) -> torch.Tensor:
        models[name].eval()
        with torch.no_grad():
            return models[name](batch).trajs

    # same weights before any step: the eval outputs must agree
    diff = float((forward("eager") - forward("compiled")).abs().max())
    start = time.perf_counter()
    for _ in range(args.warmup):
        train_step("compiled")
        forward("compiled")
    _sync(device)
    compile_s = time.perf_counter() - start
    for _ in range(args.warmup):
        train_step("eager")
        forward("eager")
    times: dict[str, list[float]] = {f"{w}_{v}": [] for w in ("train_step_b16", "fwd_b16")
                                     for v in models}
    for _ in range(args.repeats):
        for variant in models:
            for workload, fn in (("train_step_b16", train_step), ("fwd_b16", forward)):
                _sync(device)
                t0 = time.perf_counter()
                fn(variant)
                _sync(device)
                times[f"{workload}_{variant}"].append(time.perf_counter() - t0)
    medians = {k: statistics.median(v) for k, v in times.items()}
    info = cpu_info()
    result: dict[str, Any] = {
        "revision": git_revision(), "torch": torch.__version__, "python": platform.python_version(),
        "device": str(device), "threads": torch.get_num_threads(), "mode": args.mode,
        "cpu": info.to_dict(), "repeats": args.repeats, "warmup": args.warmup,
        "compile_s": compile_s, "eval_max_abs_diff": diff, "median_s": medians,
        "speedup": {w: medians[f"{w}_eager"] / medians[f"{w}_compiled"]
                    for w in ("train_step_b16", "fwd_b16")},
    }
    Path(args.json).write_text(json.dumps(result, indent=2))
    print(json.dumps({k: result[k] for k in ("compile_s", "eval_max_abs_diff", "median_s",
                                             "speedup")}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
