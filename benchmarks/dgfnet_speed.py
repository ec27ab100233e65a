"""DGFNet CPU speed: batch-1 and batch-16 forward, batch-16 training step, peak RSS.

Usage: ``python benchmarks/dgfnet_speed.py --json OUT.json [--threads 2] [--repeats 5]
[--precision fp32|bf16] [--baseline] [--checkpoint-fusion]``.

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
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from trajbench.precision import autocast, cpu_info, resolve, upcast
from trajbench.predictors.dgfnet import DGFNet, DGFNetConfig
from trajbench.predictors.dgfnet.fusion import FusionNet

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
        idx = torch.cat([torch.arange(na), a + torch.arange(nl)])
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


def _median_times(fns: dict, repeats: int) -> dict:
    """Median run time of each function after `WARMUP_RUNS` untimed runs each, the functions
    taking turns in every repeat."""
    for _ in range(WARMUP_RUNS):
        for fn in fns.values():
            fn()
    times: dict = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def _peak_rss_mib() -> float:
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / (1024 * 1024) if sys.platform == "darwin" else peak / 1024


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
        choices=("fp32", "bf16"),
        default="fp32",
        help="bf16: time fp32 and bf16 autocast in the same process and report both",
    )
    args = parser.parse_args(argv)
    precisions = ["fp32"] if args.precision == "fp32" else ["fp32", resolve("bf16", "cpu")]
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = DGFNet(DGFNetConfig(checkpoint_fusion=args.checkpoint_fusion))
    b1 = random_batch(SIZE_B1, seed=0)
    b16 = random_batch(SIZES_B16, seed=1)

    result: dict = {}
    variants = [("", FusionNet.forward)]
    if args.baseline:
        variants.append(("baseline_", reference_style_fusion))
    keys = ("fwd_b1", "fwd_b16", "train_step_b16")
    tags = {p: "" if p == "fp32" else f"{p}_" for p in precisions}
    for prefix, fusion_forward in variants:
        FusionNet.forward = fusion_forward
        result.update(_measure(model, b1, b16, args.repeats, prefix, tags))
    FusionNet.forward = variants[0][1]
    for precision, tag in tags.items():
        if args.baseline:
            ours = _trajs(model, b16, precision)
            FusionNet.forward = reference_style_fusion
            base = _trajs(model, b16, precision)
            FusionNet.forward = variants[0][1]
            result[f"{tag}baseline_max_abs_diff"] = float(
                (ours - base)[b16["agents", "mask"]].abs().max()
            )
            for key in keys:
                result[f"{tag}speedup_{key}"] = result[f"{tag}baseline_{key}"] / result[tag + key]
        if tag:
            diff = _trajs(model, b16, precision) - _trajs(model, b16, "fp32")
            result[f"{tag}max_abs_diff"] = float(diff[b16["agents", "mask"]].abs().max())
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
            "sizes_b16": SIZES_B16,
            "size_b1": SIZE_B1,
        }
    )
    with open(args.json, "w") as f:
        json.dump(result, f, indent=2)
    print(json.dumps({k: v for k, v in result.items() if not k.startswith("size")}, indent=2))
    return result


def _trajs(model: DGFNet, batch, precision: str) -> torch.Tensor:
    """Eval-mode trajectories of `model` on `batch` in `precision`, as fp32."""
    model.eval()
    with torch.no_grad(), autocast(precision, "cpu"):
        return upcast(model(batch).trajs)


def _measure(model: DGFNet, b1, b16, repeats: int, prefix: str, tags: dict[str, str]) -> dict:
    """Median times of the three workloads in every precision of `tags` (precision → key
    prefix); the precisions alternate within each repeat, so that a change of the machine's load
    during the run does not bias their ratio."""
    model.eval()

    def forward(batch, precision: str):
        def run() -> None:
            with torch.no_grad(), autocast(precision, "cpu"):
                model(batch)

        return run

    times = {
        "fwd_b1": _median_times({p: forward(b1, p) for p in tags}, 5 * repeats),
        "fwd_b16": _median_times({p: forward(b16, p) for p in tags}, repeats),
    }
    model.train()

    def train_step(precision: str):
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)

        def run() -> None:
            with autocast(precision, "cpu"):  # the forward only; loss and backward outside
                forecast = model(b16)
            if precision != "fp32":
                forecast = upcast(forecast)
            loss = model.loss(forecast, b16)["loss"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

        return run

    times["train_step_b16"] = _median_times({p: train_step(p) for p in tags}, repeats)
    return {f"{tags[p]}{prefix}{key}": t[p] for key, t in times.items() for p in tags}


if __name__ == "__main__":
    main()
