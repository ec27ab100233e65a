"""Loader throughput: DataLoader batches per second against workers, beside the training step.

Usage::

    python benchmarks/loader_throughput.py [--scenes 64] [--datasets av2,av1] [--workers 0,1,2]
        [--batch-sizes 16,32] [--epochs-timed 3] [--with-rpe] [--no-rpe] [--device cpu|cuda]
        [--threads 1] [--precision fp32|tf32|bf16] [--step-repeats 3] [--no-step]
        [--set KEY=VALUE ...] [--gpu-step 0.1] [--sharing-strategy file_descriptor|file_system]
        [--data DIR] [--cache DIR] [--smoke] [--json OUT.json] [--markdown OUT.md]

Is the data pipeline fast enough to feed a GPU? For each dataset (synthetic AV2- and AV1-format
scenes written by `trajbench.datasets.synthetic.generate`, ``--scenes`` each, seed 0, under
``--data``: a temporary folder by default, kept and reused when given), preprocessed into the
feature cache (`trajbench.engine.data.prepare_split`), the training loader is built exactly as
``trajbench train`` builds it: `SceneDataset` with the fixed mirror augmentation (p 0.3),
`EpochBatches` (shuffled, drop_last) and `trajbench.engine.data.loader` (persistent workers;
pinned memory and a non-blocking copy to the device on CUDA). One warm-up epoch spawns the
workers; then ``--epochs-timed`` epochs are timed (steady state) and reported per
``(dataset, RPE, batch, workers)``: batches/s and scenes/s over whole epochs, the wait for each
epoch's first batch, and the rate after it (the pipeline full). In the main process the same
batches are also timed stage by stage, per batch: reading and assembling the scenes
(``getitem``) and `collate_scenes` (padding and, with the RPE, the relative pose encoding),
and the batch's size.

``--with-rpe`` (the default) collates the RPE that DGFNet consumes; ``--no-rpe`` leaves it out,
as the loader of Scene-Base does; give both to time both. Beside each loader row stands the
training step time of the model that consumes that batch on this machine: ``dgfnet`` for RPE
batches, ``dgfnet_scene_base`` without (the layout's input sizes, ``--set`` overrides), one
step = forward, loss, backward and an Adam step (`dgfnet_speed.train_step`, the engine's step),
timed on the first batch of the same data, the median of ``--step-repeats`` after two warm-ups
(``--no-step`` skips it). The verdict per ``(dataset, RPE, batch)`` says how many workers feed a
GPU step of ``--gpu-step`` seconds (at least 1: without workers loading does not overlap the
step; beyond the measured counts extrapolated linearly from the best rate per worker, an
optimistic bound). ``--smoke``: 8 scenes, batches 2 and 4, workers 0 and 1, one timed epoch,
one step repeat and a tiny model (for tests); explicit options win.

The JSON (``--json``) and the markdown (``--markdown``; always printed) record the CPU (model,
torch's capability, flags), the CPU count, ``/dev/shm``, torch, the git revision and the scene
counts.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

from dgfnet_speed import WARMUP_RUNS, device_sync, parse_device, train_step  # noqa: E402

from trajbench.cli.options import UsageError, parse_assignments  # noqa: E402
from trajbench.config_fields import check_fields  # noqa: E402
from trajbench.data.batch import SceneDataset, collate_scenes  # noqa: E402
from trajbench.engine.data import (  # noqa: E402
    EpochBatches,
    epoch_batches,
    loader,
    prepare_split,
    to_device,
)
from trajbench.engine.runs import build_predictor  # noqa: E402
from trajbench.features.augment import MirrorMode  # noqa: E402
from trajbench.precision import PRECISIONS, cpu_info  # noqa: E402
from trajbench.predictors.dgfnet import DGFNetConfig  # noqa: E402
from trajbench.predictors.dgfnet.config import LAYOUT_SIZES  # noqa: E402
from trajbench.revision import git_revision  # noqa: E402

FORMATS = ("av2", "av1")
MIRROR: MirrorMode = "fixed"  # the training default, with its probability
MIRROR_PROB, SEED = 0.3, 0
#: main-process batches timed stage by stage (getitem, collate) per (dataset, RPE, batch)
STAGE_BATCHES = 8
#: the rate after each epoch's first batch is reported for epochs of at least this many batches
MIN_AFTER_FIRST = 4
DEFAULTS: dict[str, Any] = {"scenes": 64, "workers": "0,1,2", "batch_sizes": "16,32",
                            "epochs_timed": 3, "step_repeats": 3}
#: ``--smoke``: a few seconds per dataset; the model is SMALL_DGFNET of tests/engine/conftest.py
SMOKE: dict[str, Any] = {"scenes": 8, "workers": "0,1", "batch_sizes": "2,4",
                         "epochs_timed": 1, "step_repeats": 1}
SMOKE_MODEL: dict[str, Any] = {"d_actor": 16, "d_lane": 16, "d_rpe": 16, "d_embed": 16,
                               "d_decoder_first": 16, "d_decoder_final": 32, "n_interact": 1,
                               "n_scene_layer": 1, "n_edge_update_layers": 1}


def parse_ints(text: str, flag: str, minimum: int) -> list[int]:
    """``"0,1,2"`` → ``[0, 1, 2]`` (each once, in order); UsageError naming `flag` otherwise."""
    try:
        values = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UsageError(f"{flag}: expected comma-separated integers, got {text!r}") from None
    if not values or min(values) < minimum:
        raise UsageError(f"{flag}: expected integers >= {minimum}, got {text!r}")
    return list(dict.fromkeys(values))


def parse_datasets(text: str) -> list[str]:
    names = list(dict.fromkeys(x.strip() for x in text.split(",") if x.strip()))
    bad = [n for n in names if n not in FORMATS]
    if bad or not names:
        raise UsageError(f"--datasets: unknown {', '.join(bad) or 'empty list'}; use "
                         f"{' and/or '.join(FORMATS)}")
    return names


# ---- data --------------------------------------------------------------------------------------

def prepare_dataset(fmt: str, data: Path, cache: Path, scenes: int) -> tuple[SceneDataset,
                                                                             dict[str, Any]]:
    """`scenes` synthetic `fmt` train scenes under ``data/fmt`` (written where missing) in the
    feature cache under `cache`, as the training set `SceneDataset`, and what it took."""
    from trajbench.datasets.synthetic import generate
    from trajbench.datasets.synthetic_source import SyntheticAdapter

    root = data / fmt
    workers = max(1, min(8, len(os.sched_getaffinity(0))))
    t0 = time.perf_counter()
    report = generate(fmt, root, scenes, seed=SEED, split="train", workers=workers,
                      progress=False)
    t1 = time.perf_counter()
    prepared = prepare_split(SyntheticAdapter(), "synthetic", root, "train", cache,
                             limit=scenes, layout=fmt, progress=False)
    t2 = time.perf_counter()
    dataset = SceneDataset(prepared.cache_dir, mirror_mode=MIRROR, mirror_prob=MIRROR_PROB,
                           seed=SEED)
    info = {"format": fmt, "root": str(root), "scenes": len(dataset),
            "scenes_written": report.scenes_written, "generate_s": t1 - t0,
            "preprocess_s": t2 - t1, "cache_dir": str(prepared.cache_dir),
            "layout": prepared.layout}
    return dataset, info


# ---- timing ------------------------------------------------------------------------------------

def time_loader(dataset: SceneDataset, batch_size: int, workers: int, with_rpe: bool,
                epochs: int, device: torch.device) -> dict[str, Any]:
    """Steady-state throughput of the training loader: one warm-up epoch (spawns the persistent
    workers), then `epochs` timed epochs, every batch copied to `device`."""
    batches = EpochBatches(len(dataset), batch_size, SEED)
    data = loader(dataset, batches, with_rpe, workers, device)
    sync = device_sync(device)
    t0 = time.perf_counter()
    for batch in data:  # epoch 0: worker start-up
        to_device(batch, device)
    sync()
    warmup = time.perf_counter() - t0
    seconds, firsts, count, scenes = 0.0, [], 0, 0
    for epoch in range(1, epochs + 1):
        dataset.set_epoch(epoch)
        batches.set_epoch(epoch)
        start = time.perf_counter()
        first = None
        for batch in data:
            if first is None:
                first = time.perf_counter() - start
            batch = to_device(batch, device)
            count += 1
            scenes += int(batch.batch_size[0])
        sync()
        seconds += time.perf_counter() - start
        firsts.append(first or 0.0)
    del data  # shuts the persistent workers down
    rest = seconds - sum(firsts)
    per_epoch = count / epochs
    return {"batches": count, "scenes": scenes, "seconds": seconds,
            "batches_per_s": count / seconds, "scenes_per_s": scenes / seconds,
            "first_batch_ms": 1e3 * statistics.median(firsts),
            # the rate once an epoch's pipeline is full (what long epochs see); None for epochs
            # of under `MIN_AFTER_FIRST` batches, where the rest was mostly prefetched already
            "after_first_batches_per_s": (count - epochs) / rest
            if per_epoch >= MIN_AFTER_FIRST and rest > 0 else None,
            "warmup_epoch_s": warmup}


def time_stages(dataset: SceneDataset, batch_size: int, with_rpe: bool) -> dict[str, Any]:
    """Main-process time of the two stages of a batch (up to `STAGE_BATCHES` batches of epoch
    1): reading + assembling its scenes, and `collate_scenes`; medians per batch, and the
    batch's size (what a worker hands over through shared memory)."""
    reads, collates, sizes, scenes = [], [], [], 0
    for index in epoch_batches(len(dataset), batch_size, SEED, 1)[:STAGE_BATCHES]:
        t0 = time.perf_counter()
        samples = [dataset[(1, i)] for i in index]
        t1 = time.perf_counter()
        batch = collate_scenes(samples, with_rpe=with_rpe)
        t2 = time.perf_counter()
        reads.append(t1 - t0)
        collates.append(t2 - t1)
        sizes.append(sum(t.numel() * t.element_size()
                         for t in batch.values(include_nested=True, leaves_only=True)))
        scenes += len(index)
    return {"batch_mib": statistics.median(sizes) / 2**20,
            "getitem_ms_per_scene": 1e3 * sum(reads) / scenes,
            "getitem_ms_per_batch": 1e3 * statistics.median(reads),
            "collate_ms_per_batch": 1e3 * statistics.median(collates),
            "load_ms_per_batch": 1e3 * statistics.median(
                r + c for r, c in zip(reads, collates, strict=True))}


def step_predictor(with_rpe: bool) -> str:
    """The model whose step stands beside a loader row: DGFNet consumes the RPE, Scene-Base not."""
    return "dgfnet" if with_rpe else "dgfnet_scene_base"


def time_step(dataset: SceneDataset, layout: str, batch_size: int, with_rpe: bool,
              overrides: dict[str, Any], precision: str, device: torch.device,
              repeats: int) -> dict[str, Any]:
    """Median training step time of `step_predictor` on the first batch of epoch 1."""
    index = epoch_batches(len(dataset), batch_size, SEED, 1)[0]
    batch = collate_scenes([dataset[(1, i)] for i in index], with_rpe=with_rpe)
    batch = to_device(batch, device)
    name = step_predictor(with_rpe)
    torch.manual_seed(0)
    model = build_predictor(name, {**LAYOUT_SIZES[layout], **overrides}).to(device).train()
    step = train_step(model, batch, precision, device)
    sync = device_sync(device)
    for _ in range(WARMUP_RUNS):
        step()
    times = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        step()
        sync()
        times.append(time.perf_counter() - t0)
    out = {"predictor": name, "batch_scenes": len(index), "step_s": statistics.median(times),
           "repeats": repeats, "precision": precision}
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
        step()
        torch.cuda.synchronize(device)
        out["max_memory_mib"] = torch.cuda.max_memory_allocated(device) / 2**20
    return out


# ---- verdicts and report -----------------------------------------------------------------------

def verdicts(rows: list[dict[str, Any]], steps: list[dict[str, Any]], gpu_step: float,
             cpus: int) -> list[dict[str, Any]]:
    """Per ``(dataset, with_rpe, batch_size)`` of `rows`: the best loader rate, and the fewest
    workers (at least 1: without workers loading does not overlap the step) whose rate reaches
    ``1 / gpu_step`` batches/s; when no measured count reaches it, extrapolated linearly from
    the best rate per worker (the main process's rate when only 0 was measured)."""
    target = 1.0 / gpu_step
    groups: dict[tuple[str, bool, int], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["dataset"], row["with_rpe"], row["batch_size"]), []).append(row)
    found = {(s["dataset"], s["with_rpe"], s["batch_size"]): s for s in steps}
    out = []
    for (dataset, with_rpe, batch), group in groups.items():
        group = sorted(group, key=lambda r: r["workers"])
        best = max(group, key=lambda r: r["batches_per_s"])
        parallel = [r for r in group if r["workers"] > 0]
        enough = [r for r in parallel if r["batches_per_s"] >= target]
        extrapolated = not enough
        if enough:
            needs = enough[0]["workers"]
        else:
            per_worker = max(r["batches_per_s"] / max(r["workers"], 1) for r in parallel or group)
            needs = max(math.ceil(target / per_worker), parallel[-1]["workers"] + 1 if parallel
                        else 1)
        rpe = "RPE" if with_rpe else "no RPE"
        line = (f"{dataset.upper()}, batch {batch}, {rpe}: the loader feeds "
                f"{best['batches_per_s']:.1f} steps/s (best: {best['workers']} workers); a "
                f"{gpu_step:g} s GPU step needs {target:g}/s: needs >= {needs} workers")
        if extrapolated:
            line += (f" (extrapolated linearly beyond the {group[-1]['workers']} measured; "
                     f"this machine has {cpus} CPUs)")
        if group[0]["workers"] == 0:
            line += (f"; with 0 workers loading adds {1e3 / group[0]['batches_per_s']:.0f} ms "
                     "to every step")
        step = found.get((dataset, with_rpe, batch))
        if step is not None:
            line += (f"; here a {step['predictor']} training step takes {step['step_s']:.3g} s "
                     f"({1 / step['step_s']:.2f} steps/s)")
        out.append({"dataset": dataset, "with_rpe": with_rpe, "batch_size": batch,
                    "target_batches_per_s": target, "best_batches_per_s": best["batches_per_s"],
                    "best_workers": best["workers"], "needs_workers": needs,
                    "extrapolated": extrapolated, "line": line})
    return out


def format_markdown(result: dict[str, Any]) -> str:
    """The results of `run` as a markdown report (header, table, verdict lines)."""
    cpu, s = result["cpu"], result["settings"]
    scenes = ", ".join(f"{d['format'].upper()} {d['scenes']}" for d in result["datasets"])
    shm = f"{result['shm_mib']:,.0f} MiB" if result.get("shm_mib") else "unknown"
    lines = [
        f"# Loader throughput at {result['revision']}",
        "",
        f"CPU: {cpu['model']}, {result['cpu_count']} CPUs ({result['cpu_affinity']} usable), "
        f"torch CPU capability {cpu['capability']}, flags {', '.join(cpu['flags']) or 'none'}; "
        f"torch {result['torch']}; device {result['device']}; main-process torch threads "
        f"{s['threads']}; /dev/shm {shm}.",
        "",
        f"Data: synthetic train scenes ({scenes}; seed {SEED}), the training loader "
        f"(`trajbench.engine.data.loader`, {s['mirror']} mirror p {s['mirror_prob']}, "
        f"persistent workers, sharing strategy {s.get('sharing_strategy', 'unknown')}), "
        f"{s['epochs_timed']} epoch(s) timed after one warm-up epoch. "
        "Stage columns: the main process, medians per batch.",
    ]
    if result["steps"]:
        lines += ["", f"Step: a training step (forward, loss, backward, Adam; "
                  f"`dgfnet_speed.train_step`) of `dgfnet` on RPE batches and "
                  f"`dgfnet_scene_base` without, in {s['precision']} on {result['device']}, on "
                  f"the first batch of the same data, median of {s['step_repeats']} after "
                  f"{WARMUP_RUNS} warm-ups; config overrides: "
                  f"{json.dumps(s['overrides']) if s['overrides'] else 'none'}."]
    lines += ["", "| dataset | RPE | batch | workers | batches/s | scenes/s | first batch ms | "
              "batches/s after the first | getitem ms/batch | collate ms/batch | MiB/batch | "
              "step s | loader / step |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    steps = {(x["dataset"], x["with_rpe"], x["batch_size"]): x for x in result["steps"]}
    for r in result["rows"]:
        step = steps.get((r["dataset"], r["with_rpe"], r["batch_size"]))
        step_s = f"{step['step_s']:.3g}" if step else "-"
        ratio = f"{r['batches_per_s'] * step['step_s']:.1f}x" if step else "-"
        after = r.get("after_first_batches_per_s")
        lines.append(
            f"| {r['dataset'].upper()} | {'yes' if r['with_rpe'] else 'no'} | {r['batch_size']} "
            f"| {r['workers']} | {r['batches_per_s']:.2f} | {r['scenes_per_s']:.1f} | "
            f"{r['first_batch_ms']:.0f} | {'-' if after is None else f'{after:.2f}'} | "
            f"{r['getitem_ms_per_batch']:.1f} | "
            f"{r['collate_ms_per_batch']:.1f} | {r['batch_mib']:.1f} | {step_s} | {ratio} |")
    lines += ["", "batches/s: whole timed epochs, each starting with an empty pipeline (its "
              "first batch waits for a full load: the \"first batch\" column); \"after the "
              "first\": the rate once the pipeline is full, what long epochs see (\"-\": epochs of "
              f"under {MIN_AFTER_FIRST} batches). \"loader / "
              "step\": loader batches per training step time here (above 1x the loader keeps up "
              "with this machine's step). The verdicts use the whole-epoch rate (conservative "
              "for long epochs).", "", "## Verdict", ""]
    lines += [f"- {v['line']}" for v in result["verdicts"]]
    return "\n".join(lines) + "\n"


def shm_mib() -> float | None:
    """The size of ``/dev/shm``: workers hand their batches over through it."""
    try:
        st = os.statvfs("/dev/shm")
    except OSError:
        return None
    return st.f_blocks * st.f_frsize / 2**20


@contextmanager
def data_folder(path: str | None) -> Iterator[Path]:
    """`path`, or a temporary folder removed afterwards."""
    if path is not None:
        Path(path).mkdir(parents=True, exist_ok=True)
        yield Path(path)
        return
    with tempfile.TemporaryDirectory(prefix="loader-throughput-") as tmp:
        yield Path(tmp)


def run(args: argparse.Namespace) -> dict[str, Any]:
    """Every measurement of the module docstring, as one JSON-able dict."""
    device: torch.device = args.device
    torch.set_num_threads(args.threads)
    if args.sharing_strategy:
        torch.multiprocessing.set_sharing_strategy(args.sharing_strategy)
    rpe_modes = [m for m, on in ((True, args.with_rpe or not args.no_rpe), (False, args.no_rpe))
                 if on]
    rows: list[dict[str, Any]] = []
    steps: list[dict[str, Any]] = []
    datasets = []
    with data_folder(args.data) as data:
        cache = Path(args.cache) if args.cache else data / "cache"
        for fmt in args.datasets:
            print(f"[loader] {fmt}: {args.scenes} scenes", file=sys.stderr, flush=True)
            dataset, info = prepare_dataset(fmt, data, cache, args.scenes)
            datasets.append(info)
            for with_rpe in rpe_modes:
                for batch in args.batch_sizes:
                    stages = time_stages(dataset, batch, with_rpe)
                    for workers in args.workers:
                        row = {"dataset": fmt, "with_rpe": with_rpe, "batch_size": batch,
                               "workers": workers,
                               **time_loader(dataset, batch, workers, with_rpe,
                                             args.epochs_timed, device), **stages}
                        rows.append(row)
                        print(f"[loader] {fmt} b{batch} rpe={with_rpe} w{workers}: "
                              f"{row['batches_per_s']:.2f} batches/s", file=sys.stderr,
                              flush=True)
                    if args.step:
                        step = time_step(dataset, info["layout"], batch, with_rpe, args.overrides,
                                         args.precision, device, args.step_repeats)
                        steps.append({"dataset": fmt, "with_rpe": with_rpe,
                                      "batch_size": batch, **step})
    cpus = os.cpu_count() or 1
    result: dict[str, Any] = {
        "benchmark": "loader_throughput",
        "revision": git_revision(),
        "torch": torch.__version__,
        "cpu": cpu_info().to_dict(),
        "cpu_count": cpus,
        "cpu_affinity": len(os.sched_getaffinity(0)),
        "shm_mib": shm_mib(),
        "device": str(device),
        "settings": {"scenes": args.scenes, "datasets": args.datasets, "workers": args.workers,
                     "batch_sizes": args.batch_sizes, "epochs_timed": args.epochs_timed,
                     "rpe": rpe_modes, "threads": args.threads, "precision": args.precision,
                     "step_repeats": args.step_repeats, "step": args.step,
                     "overrides": args.overrides, "gpu_step_s": args.gpu_step,
                     "mirror": MIRROR, "mirror_prob": MIRROR_PROB, "smoke": args.smoke,
                     "sharing_strategy": torch.multiprocessing.get_sharing_strategy()},
        "datasets": datasets,
        "rows": rows,
        "steps": steps,
    }
    if device.type == "cuda":
        result["cuda_device"] = torch.cuda.get_device_name(device)
    result["verdicts"] = verdicts(rows, steps, args.gpu_step, len(os.sched_getaffinity(0)))
    return result


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, help=f"scenes per dataset (default {DEFAULTS['scenes']})")
    p.add_argument("--datasets", default="av2,av1", help="av2 and/or av1 (default av2,av1)")
    p.add_argument("--workers", help=f"worker counts (default {DEFAULTS['workers']})")
    p.add_argument("--batch-sizes", help=f"batch sizes (default {DEFAULTS['batch_sizes']})")
    p.add_argument("--epochs-timed", type=int,
                   help=f"timed epochs after the warm-up (default {DEFAULTS['epochs_timed']})")
    p.add_argument("--with-rpe", action="store_true", help="collate the RPE (the default)")
    p.add_argument("--no-rpe", action="store_true", help="without the RPE (with --with-rpe: both)")
    p.add_argument("--device", default="cpu", help="cpu (default), cuda or cuda:N")
    p.add_argument("--threads", type=int, default=1,
                   help="main-process torch threads (1: more oversubscribe a small machine)")
    p.add_argument("--precision", default="fp32", help="of the training step (fp32)")
    p.add_argument("--step-repeats", type=int,
                   help=f"timed training steps (default {DEFAULTS['step_repeats']})")
    p.add_argument("--no-step", dest="step", action="store_false", help="no training step")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="DGFNet config override of the step's model (JSON value)")
    p.add_argument("--sharing-strategy", choices=("file_descriptor", "file_system"),
                   help="torch.multiprocessing sharing strategy of the workers' batches "
                   "(default: torch's)")
    p.add_argument("--gpu-step", type=float, default=0.1,
                   help="the GPU step time (s) the verdict is for (0.1)")
    p.add_argument("--data", help="data folder (kept, reused; default: a temporary one)")
    p.add_argument("--cache", help="feature cache root (default: DATA/cache)")
    p.add_argument("--smoke", action="store_true", help="tiny sizes and model, for tests")
    p.add_argument("--json", help="write the results here")
    p.add_argument("--markdown", help="write the markdown report here")
    args = p.parse_args(argv)
    preset = SMOKE if args.smoke else DEFAULTS
    for key, value in preset.items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    try:
        args.workers = parse_ints(args.workers, "--workers", 0)
        args.batch_sizes = parse_ints(args.batch_sizes, "--batch-sizes", 1)
        args.datasets = parse_datasets(args.datasets)
        args.device = parse_device(args.device)
        for flag, value, low in (("--scenes", args.scenes, 1), ("--epochs-timed",
                                 args.epochs_timed, 1), ("--step-repeats", args.step_repeats, 1),
                                 ("--threads", args.threads, 1)):
            if value < low:
                raise UsageError(f"{flag}: expected an integer >= {low}, got {value}")
        if not args.gpu_step > 0:
            raise UsageError(f"--gpu-step: expected seconds > 0, got {args.gpu_step}")
        if args.precision not in PRECISIONS or args.precision == "auto":
            raise UsageError(f"--precision: expected one of fp32, tf32, bf16, got "
                             f"{args.precision!r}")
        overrides = dict(SMOKE_MODEL) if args.smoke and not args.set else {}
        overrides.update(parse_assignments(args.set, "--set"))
        args.overrides = check_fields(DGFNetConfig, overrides, "--set", "predictor dgfnet")
    except ValueError as exc:  # UsageError, ConfigValueError, parse_device
        p.error(str(exc))
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        result = run(args)
    except (ValueError, OSError) as exc:  # no scenes, an unwritable folder, ...
        print(f"error: {exc}", file=sys.stderr)
        return 2
    text = format_markdown(result)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
