"""DGFNet speed: batch-1 and batch-16 forward, batch-16 training step, peak RSS (CPU or CUDA).

Usage: ``python benchmarks/dgfnet_speed.py --json OUT.json [--threads 2] [--repeats 5]
[--precision fp32|bf16|tf32|tf32,bf16] [--baseline] [--checkpoint-fusion] [--device cpu|cuda|cuda:N]
[--batch-size 16|32|...] [--size-scale F] [--set KEY=VALUE ...]``.

Inputs are random but well-formed padded batches (``tests/support/dgfnet_synthetic.py``) of
fixed scene sizes (actors x lane segments): 16 scenes for the batch-16 numbers and one 15x123
scene for batch 1. A training step is forward, loss, backward and an Adam step. Times are the
median of ``--repeats`` runs after two warm-up runs (5x as many for the short batch-1 forward).
``--checkpoint-fusion`` times the model built with ``checkpoint_fusion=True`` (recomputed fusion
tiles: less training memory, slower); peak RSS is per process, so compare it across runs.

``--baseline`` also times the same model with its fusion transformer swapped for the reference's
arithmetic (a Python loop over samples on unpadded tokens, repeated node copies, the 384-wide
memory concatenation, full key/value projections of the N x N memories): the part that
dominates the reference's run time (section 10). The rest of the reference's overheads (padding
loops, per-call NaN asserts) are not reproduced, so the baseline is a lower bound on the
reference's time. Both variants run in the same process on the same inputs, so their ratio is
meaningful on a shared machine.

``--precision bf16`` times every variant twice in the same process, in fp32 and under bfloat16
autocast (`trajbench.precision`: fp32 weights and Adam state, softmax over modes, difficulty
masker and loss in fp32), the two taking turns within each repeat so that a change of load does
not bias their ratio, and reports both: the fp32 keys as without it, the bf16 ones prefixed
``bf16_``, the ratios ``bf16_vs_fp32_<key>`` (fp32 time / bf16 time: above 1, bf16 is faster)
and the largest trajectory difference of the two in eval mode (``bf16_max_abs_diff``, metres).
On a CPU without bf16 hardware it warns and runs (much slower). The JSON always records the
CPU (model, torch's capability, the SIMD / bf16 flags of ``/proc/cpuinfo``) and the precisions.

``--precision`` takes a comma-separated list: every precision named is timed beside fp32 in the
same way (``tf32,bf16`` gives the ``tf32_`` and the ``bf16_`` keys). ``tf32`` runs the forward
passes in `trajbench.precision.autocast` ``("tf32", device)`` and a whole training step in
``tf32_flags`` (as the engine does): TF32 matmuls on CUDA (and ``fp32`` strictly without TF32),
plain fp32 on a CPU (there it is a control: its ratio to fp32 should be 1).

``--device cuda`` (or ``cuda:N``) runs the model and the batches on that GPU, synchronises it
before every clock read and reports, per workload and precision, the peak of
``torch.cuda.max_memory_allocated`` over one more run after ``reset_peak_memory_stats``
(``<key>_max_memory_mib``, e.g. ``train_step_b16_max_memory_mib``; the training step's includes
the weights, gradients and Adam state). ``--batch-size N`` (a multiple of 16) uses the 16
reference sizes N / 16 times over (32: each size twice, same seed), and the keys say so
(``fwd_b32``, ``train_step_b32``). ``--set KEY=VALUE`` overrides DGFNet config fields (JSON
values) and ``--size-scale F`` multiplies every scene size by F: a small model on small scenes
for a smoke run (both recorded: ``config_overrides``, ``size_scale``). The JSON also records the
device, the batch size and the git revision. The defaults (CPU, batch 16, no ``--set``) time
exactly what they did before these options and write the same keys (plus ``device``,
``batch_size``, ``revision``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import resource
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from trajbench import precision as precision_module
from trajbench.cli.options import UsageError, parse_assignments
from trajbench.precision import PRECISIONS, autocast, cpu_info, resolve, upcast
from trajbench.predictors.dgfnet import DGFNet, DGFNetConfig
from trajbench.predictors.dgfnet.fusion import FusionNet
from trajbench.revision import git_revision

# the batch maker is a test helper (tests/support, also on pytest's pythonpath)
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "support"))
from dgfnet_synthetic import random_batch  # noqa: E402

SIZES_B16 = [
    (5, 134),
    (7, 140),
    (8, 147),
    (9, 112),
    (10, 100),
    (11, 74),
    (12, 166),
    (13, 117),
    (14, 93),
    (15, 123),
    (16, 60),
    (18, 85),
    (20, 128),
    (22, 106),
    (26, 185),
    (34, 155),
]
SIZE_B1 = [(15, 123)]


def reference_style_fusion(self: FusionNet, actors, lanes, agent_mask, lane_mask, rpe):
    """`FusionNet.forward` computed the reference's way, one sample at a time."""
    b, a, d = actors.shape
    pa, pl = self.proj_actor(actors), self.proj_lane(lanes)
    outs = []
    for i in range(b):
        na, nl = int(agent_mask[i].sum()), int(lane_mask[i].sum())
        x = torch.cat([pa[i, :na], pl[i, :nl]])
        dev = x.device
        idx = torch.cat([torch.arange(na, device=dev), a + torch.arange(nl, device=dev)])
        edge = self.proj_rpe_scene(rpe[i][:, idx][:, :, idx].permute(1, 2, 0))  # [key, query, d]
        for layer in self.fuse_scene.fusion:
            n = x.shape[0]
            src = x.unsqueeze(0).repeat(n, 1, 1)  # query token at [key, query]
            tar = x.unsqueeze(1).repeat(1, n, 1)  # key token
            mem = layer.proj_memory(torch.cat([edge, src, tar], dim=-1))
            if layer.update_edge:
                edge = layer.norm_edge(edge + layer.proj_edge(mem))
            mha = layer.multihead_attn
            att = F.multi_head_attention_forward(
                x[None],
                mem,
                mem,
                d,
                mha.n_head,
                mha.in_proj_weight,
                mha.in_proj_bias,
                None,
                None,
                False,
                mha.dropout.p,
                mha.out_proj.weight,
                mha.out_proj.bias,
                training=self.training,
                need_weights=False,
            )[0][0]
            x = layer.norm2(x + layer.dropout2(att))
            x = layer.norm3(
                x + layer.dropout3(layer.linear2(layer.dropout(F.relu(layer.linear1(x)))))
            )
        out = x.new_zeros(a, d)
        out[:na] = x[:na]
        outs.append(out)
    return torch.stack(outs)


#: untimed runs of every function before the timed ones: the first two training steps of a
#: process are 1.5-2.5x slower than the rest (allocator growth, oneDNN kernel setup; measured on
#: an AMD EPYC in issue 13), so one warm-up run biased the medians of 3-5 repeats
WARMUP_RUNS = 2


def _no_sync() -> None:
    pass


def device_sync(device: torch.device) -> Callable[[], None]:
    """What to call before reading a clock on `device`: ``torch.cuda.synchronize`` on CUDA
    (kernels run asynchronously), nothing on a CPU."""
    if device.type == "cuda":
        return lambda: torch.cuda.synchronize(device)
    return _no_sync


def _median_times(fns: dict, repeats: int, sync: Callable[[], None] = _no_sync) -> dict:
    """Median run time of each function after `WARMUP_RUNS` untimed runs each, the functions
    taking turns in every repeat; `sync` runs before each clock read (`device_sync`)."""
    for _ in range(WARMUP_RUNS):
        for fn in fns.values():
            fn()
    times: dict = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            sync()
            start = time.perf_counter()
            fn()
            sync()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def _peak_memory_mib(fns: dict, device: torch.device) -> dict:
    """``torch.cuda.max_memory_allocated`` (MiB) over one run of each function, the peak reset
    before it (CUDA only)."""
    peaks = {}
    for name, fn in fns.items():
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        fn()
        torch.cuda.synchronize(device)
        peaks[name] = torch.cuda.max_memory_allocated(device) / 2**20
    return peaks


def _peak_rss_mib() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024 * 1024) if sys.platform == "darwin" else peak / 1024


def batch_sizes(batch_size: int, scale: float = 1.0) -> list[tuple[int, int]]:
    """The scene sizes of a batch of `batch_size` (a positive multiple of 16): the 16 reference
    sizes `SIZES_B16`, ``batch_size / 16`` times over, each count times `scale` (rounded, at
    least 1)."""
    if batch_size <= 0 or batch_size % len(SIZES_B16):
        raise ValueError(f"--batch-size must be a positive multiple of {len(SIZES_B16)} (the "
                         f"reference sizes repeated), got {batch_size}")
    return scale_sizes(SIZES_B16 * (batch_size // len(SIZES_B16)), scale)


def scale_sizes(sizes: list[tuple[int, int]], scale: float) -> list[tuple[int, int]]:
    """`sizes` with both counts times `scale` (rounded, at least 1); `sizes` itself for 1."""
    if not scale > 0:
        raise ValueError(f"--size-scale must be positive, got {scale}")
    if scale == 1.0:
        return sizes
    return [(max(1, round(a * scale)), max(1, round(n * scale))) for a, n in sizes]


def parse_precisions(text: str) -> list[str]:
    """``"tf32,bf16"`` → ``["fp32", "tf32", "bf16"]``: fp32 first, then the others named, each
    once. Raises ValueError for a name `trajbench.precision` does not know (or ``auto``)."""
    names = [p.strip() for p in text.split(",") if p.strip()]
    known = [p for p in PRECISIONS if p != "auto"]
    bad = [p for p in names if p not in known]
    if bad or not names:
        raise ValueError(f"--precision: unknown {', '.join(bad) or 'empty list'}; use a comma-"
                         f"separated list of {', '.join(known)} (this trajbench's "
                         "trajbench.precision.PRECISIONS)")
    return ["fp32", *dict.fromkeys(p for p in names if p != "fp32")]


def parse_device(text: str) -> torch.device:
    """`text` as a device (``cpu``, ``cuda``, ``cuda:N``); ValueError when CUDA is asked for
    and absent, or the index does not exist."""
    try:
        device = torch.device(text)
    except RuntimeError:
        raise ValueError(f"--device: not a device: {text!r} (use cpu, cuda or cuda:N)") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"--device {text}: CUDA is not available on this machine")
        index = 0 if device.index is None else device.index
        if index >= torch.cuda.device_count():
            raise ValueError(f"--device {text}: only {torch.cuda.device_count()} CUDA device(s)")
        device = torch.device("cuda", index)
    elif device.type != "cpu":
        raise ValueError(f"--device: {text!r} is neither cpu nor cuda")
    return device


def cuda_facts(device: torch.device) -> dict[str, Any]:
    """The CUDA device in numbers: name, compute capability, memory, torch's CUDA version."""
    props = torch.cuda.get_device_properties(device)
    return {"name": props.name, "capability": f"{props.major}.{props.minor}",
            "total_memory_mib": props.total_memory / 2**20,
            "multiprocessors": props.multi_processor_count, "torch_cuda": torch.version.cuda}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, help="where to write the results")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument(
        "--baseline",
        action="store_true",
        help="also time the reference-style fusion (slow) and report speed-ups",
    )
    parser.add_argument(
        "--checkpoint-fusion",
        action="store_true",
        help="build the model with checkpoint_fusion=True (less memory in training)",
    )
    parser.add_argument(
        "--precision",
        default="fp32",
        help="fp32, or a comma-separated list of bf16 / tf32 (e.g. tf32,bf16): time each in the "
        "same process beside fp32 and report all",
    )
    parser.add_argument("--device", default="cpu", help="cpu (default), cuda or cuda:N")
    parser.add_argument("--batch-size", type=int, default=16,
                        help="a multiple of 16: the 16 reference scene sizes repeated (default 16)")
    parser.add_argument("--size-scale", type=float, default=1.0,
                        help="scale every scene size (actors, lanes) by this factor (a smoke run: "
                        "0.25); the default 1 is the reference sizes")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="DGFNet config override (JSON value), e.g. --set d_embed=16")
    args = parser.parse_args(argv)
    try:
        precisions = parse_precisions(args.precision)
        device = parse_device(args.device)
        sizes = batch_sizes(args.batch_size, args.size_scale)
        size_b1 = scale_sizes(SIZE_B1, args.size_scale)
        overrides = parse_assignments(args.set, "--set")
        config = DGFNetConfig(checkpoint_fusion=args.checkpoint_fusion, **overrides)
    except (ValueError, UsageError) as exc:
        parser.error(str(exc))
    except TypeError as exc:  # an unknown config field
        parser.error(f"--set: {exc}")
    for p in precisions[1:]:
        resolve(p, device)  # the one-line warning where bf16 lacks hardware
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = DGFNet(config).to(device)
    n = args.batch_size
    b1 = random_batch(size_b1, config=config, seed=0).to(device)
    bn = random_batch(sizes, config=config, seed=1).to(device)

    result: dict = {}
    variants = [("", FusionNet.forward)]
    if args.baseline:
        variants.append(("baseline_", reference_style_fusion))
    keys = ("fwd_b1", f"fwd_b{n}", f"train_step_b{n}")
    tags = {p: "" if p == "fp32" else f"{p}_" for p in precisions}
    for prefix, fusion_forward in variants:
        FusionNet.forward = fusion_forward
        result.update(_measure(model, b1, bn, args.repeats, prefix, tags, device))
    FusionNet.forward = variants[0][1]
    mask = bn["agents", "mask"]
    for precision, tag in tags.items():
        if args.baseline:
            ours = _trajs(model, bn, precision, device)
            FusionNet.forward = reference_style_fusion
            base = _trajs(model, bn, precision, device)
            FusionNet.forward = variants[0][1]
            result[f"{tag}baseline_max_abs_diff"] = float((ours - base)[mask].abs().max())
            for key in keys:
                result[f"{tag}speedup_{key}"] = result[f"{tag}baseline_{key}"] / result[tag + key]
        if tag:
            diff = _trajs(model, bn, precision, device) - _trajs(model, bn, "fp32", device)
            result[f"{tag}max_abs_diff"] = float(diff[mask].abs().max())
            for prefix, _ in variants:
                for key in keys:
                    result[f"{tag}vs_fp32_{prefix}{key}"] = (
                        result[prefix + key] / result[tag + prefix + key]
                    )
    result.update(
        {
            "peak_rss_mib": _peak_rss_mib(),
            "threads": args.threads,
            "checkpoint_fusion": args.checkpoint_fusion,
            "repeats": args.repeats,
            "precision": precisions,
            "cpu": cpu_info().to_dict(),
            "torch": torch.__version__,
            "machine": platform.machine(),
            "device": str(device),
            "batch_size": n,
            "revision": git_revision(),
            "sizes_b16": SIZES_B16,
            "size_b1": SIZE_B1,
        }
    )
    if overrides:
        result["config_overrides"] = overrides
    if args.size_scale != 1.0:
        result.update(size_scale=args.size_scale, sizes=sizes, size_b1_scaled=size_b1)
    if device.type == "cuda":
        result["cuda"] = cuda_facts(device)
    with open(args.json, "w") as f:
        json.dump(result, f, indent=2)
    print(json.dumps({k: v for k, v in result.items() if not k.startswith("size")}, indent=2))
    return result


def _trajs(model: DGFNet, batch, precision: str, device: torch.device) -> torch.Tensor:
    """Eval-mode trajectories of `model` on `batch` in `precision`, as fp32."""
    model.eval()
    with torch.no_grad(), autocast(precision, device):
        return upcast(model(batch).trajs)


def train_step(model: DGFNet, batch, precision: str, device: torch.device,
               optimizer: torch.optim.Optimizer | None = None) -> Callable[[], None]:
    """One training step of `model` (train mode) on `batch` as a function: forward in
    `precision`'s autocast, the loss on upcast outputs and backward outside it, an Adam step
    (lr 1e-4; a new Adam unless `optimizer`), as the engine's training loop does; on CUDA the
    whole step holds `trajbench.precision.tf32_flags` (as the engine holds them around a run:
    the backward of a ``tf32`` step in TF32 too, of an ``fp32`` one strict)."""
    opt = optimizer or torch.optim.Adam(model.parameters(), lr=1e-4)
    flags = getattr(precision_module, "tf32_flags", None)

    def run() -> None:
        with flags(precision, device) if flags else contextlib.nullcontext():
            with autocast(precision, device):  # the forward only; loss and backward outside
                forecast = model(batch)
            if precision != "fp32":
                forecast = upcast(forecast)
            loss = model.loss(forecast, batch)["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

    return run


def _measure(model: DGFNet, b1, bn, repeats: int, prefix: str, tags: dict[str, str],
             device: torch.device) -> dict:
    """Median times of the three workloads (batch-1 and batch-n forward, batch-n training
    step) in every precision of `tags` (precision → key prefix); the precisions alternate
    within each repeat, so that a change of the machine's load during the run does not bias
    their ratio. On CUDA also each one's peak allocated memory (``<key>_max_memory_mib``)."""
    n = bn.batch_size[0]
    sync = device_sync(device)
    model.eval()

    def forward(batch, precision: str):
        def run() -> None:
            with torch.no_grad(), autocast(precision, device):
                model(batch)

        return run

    fns = {"fwd_b1": {p: forward(b1, p) for p in tags},
           f"fwd_b{n}": {p: forward(bn, p) for p in tags}}
    times = {
        "fwd_b1": _median_times(fns["fwd_b1"], 5 * repeats, sync),
        f"fwd_b{n}": _median_times(fns[f"fwd_b{n}"], repeats, sync),
    }
    memory = {}
    if device.type == "cuda":
        memory = {key: _peak_memory_mib(f, device) for key, f in fns.items()}
    model.train()
    steps = {p: train_step(model, bn, p, device) for p in tags}
    times[f"train_step_b{n}"] = _median_times(steps, repeats, sync)
    if device.type == "cuda":
        memory[f"train_step_b{n}"] = _peak_memory_mib(steps, device)
    out = {f"{tags[p]}{prefix}{key}": t[p] for key, t in times.items() for p in tags}
    out.update({f"{tags[p]}{prefix}{key}_max_memory_mib": m[p]
                for key, m in memory.items() for p in tags})
    return out


if __name__ == "__main__":
    main()
