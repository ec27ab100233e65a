"""GPU check: one command that runs trajbench's device checks on a CUDA machine into one JSON.

Usage::

    python benchmarks/gpu_check.py [--json gpu_check.json] [--workdir DIR] [--keep]
                                   [--parts NAME,...] [--budget SECONDS] [--jobs N]
                                   [--device-tests-k EXPR] [--dry-run]

At most 8 minutes on one GPU (``--budget``, 470 s: each part's timeout is cut to what is left).
The JSON records the device (name, compute capability, memory, driver), torch and its CUDA,
the CPU (`trajbench.precision.cpu_info`), the git revision, and per part its command(s), rc,
wall time, the tail of its output and its parsed JSON result; a failed part does not stop the
others (a part that needs it is skipped, saying why). ``status`` is ``ok`` when every part ran
with rc 0 or was left out on purpose with a reason; the exit code is 0 then, else 1. Parts, each
in its own subprocess (its own process group, killed on timeout), progress on stderr:

* ``data``: synthetic AV1 train and val scenes (``trajbench data synth``);
* ``device_tests``: ``TRAJBENCH_TEST_DEVICE=cuda python -m pytest -q tests/device``;
* ``speed_b16``, ``speed_b32``: ``benchmarks/dgfnet_speed.py`` in fp32, tf32 and bf16 (step
  time, batch-1 forward, ``max_memory_allocated``);
* ``loader``: ``benchmarks/loader_throughput.py`` (AV1 and AV2, batches 16 and 32, with and
  without the RPE, against the DataLoader workers, beside the GPU step; it writes its AV2
  scenes itself);
* ``train_eval``: a 1-epoch ``python -m trajbench train`` of ``dgfnet`` on the AV1 data, then
  ``python -m trajbench eval`` of it on val (metrics, times);
* ``ddp_train``: the same training under ``python -m torch.distributed.run --nproc_per_node 1``
  (tiny: 16 scenes, batch 8).

``--dry-run`` runs the same parts on the CPU at smoke size (a tiny DGFNet, ``--size-scale
0.2``, 8 scenes, ``--repeats 1``, two parts at a time: ``--jobs``) in under a minute on two
cores, so that CI keeps the harness alive; there the device suite is skipped with the reason in
the JSON (``--device-tests-k EXPR`` runs that subset of it on the virtual device instead).
Without ``--dry-run`` and without CUDA it prints one line and exits with code 2. ``--parts``
runs a subset (a part whose prerequisite is not selected uses what ``--workdir`` holds).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import torch

from trajbench.precision import cpu_info
from trajbench.revision import git_revision

REPO = Path(__file__).resolve().parents[1]
BENCH = REPO / "benchmarks"
PY = sys.executable
#: the tiny DGFNet of the dry run (SMALL_DGFNET of tests/engine/conftest.py)
TINY_DGFNET = {"d_actor": 16, "d_lane": 16, "d_rpe": 16, "d_embed": 16, "d_decoder_first": 16,
               "d_decoder_final": 32, "n_interact": 1, "n_scene_layer": 1,
               "n_edge_update_layers": 1}
PART_NAMES = ("data", "device_tests", "speed_b16", "speed_b32", "loader", "train_eval",
              "ddp_train")
TAIL_CHARS = 4000
#: a part is not started with less time than this left in the budget
MIN_PART_S = 5.0


@dataclass
class Part:
    """One check: its commands (run in order, each ``(label, argv)``), a timeout for all of
    them, the parts it needs, and how to read its result afterwards."""

    name: str
    what: str
    steps: list[tuple[str, list[str]]]
    timeout_s: float
    needs: tuple[str, ...] = ()
    env: dict[str, str] = field(default_factory=dict)
    #: why the part is left out on purpose (then it counts as passed)
    skip: str | None = None
    result: Callable[[str], Any] | None = None


@dataclass(frozen=True)
class Scale:
    """The sizes of a full (GPU) or dry (CPU) check."""

    device: str
    train_scenes: int
    val_scenes: int
    synth_workers: int
    train_batch: int
    ddp_scenes: int
    ddp_batch: int
    timeouts: dict[str, float]
    extra_env: dict[str, str]


def scale(dry: bool, cpus: int) -> Scale:
    if dry:
        return Scale("cpu", 8, 4, 1, 4, 8, 4,
                     dict.fromkeys(PART_NAMES, 90.0), {"OMP_NUM_THREADS": "1"})
    return Scale("cuda", 64, 32, max(1, min(8, cpus)), 16, 16, 8,
                 {"data": 90, "device_tests": 150, "speed_b16": 120, "speed_b32": 120,
                  "loader": 180, "train_eval": 180, "ddp_train": 120}, {})


# ---- results of the parts ----------------------------------------------------------------------

def read_json(path: Path) -> Any:
    return json.loads(Path(path).read_text())


def json_file(path: Path) -> Callable[[str], Any]:
    """A part's `Part.result` that reads the JSON file its command wrote."""
    return lambda _output: read_json(path)


def pytest_summary(output: str) -> dict[str, Any]:
    """Counts from pytest's last summary line (``3 passed, 1 skipped in 2.1s``)."""
    lines = [x for x in output.splitlines() if re.search(r"\bin [\d.]+s\b", x)]
    if not lines:
        return {}
    counts = re.findall(r"(\d+) (passed|failed|skipped|errors?|xfailed|xpassed|deselected)",
                        lines[-1])
    out: dict[str, Any] = {kind.rstrip("s") if kind.startswith("error") else kind: int(n)
                           for n, kind in counts}
    out["line"] = lines[-1].strip("= ")
    return out


def data_counts(data: Path) -> dict[str, int]:
    return {"av1_train": len(list((data / "av1" / "train" / "data").glob("*.csv"))),
            "av1_val": len(list((data / "av1" / "val" / "data").glob("*.csv")))}


def run_summary(run: Path) -> dict[str, Any]:
    """What a training run folder says about itself: metrics (without the history) and
    the world size."""
    metrics = read_json(run / "metrics.json")
    config = read_json(run / "config.json")
    out = {k: v for k, v in metrics.items() if k != "history"}
    out["world_size"] = config["spec"].get("world_size")
    out["device"] = config.get("runtime", {}).get("device")
    return out


def train_eval_result(run: Path) -> dict[str, Any]:
    evaluated = read_json(run / "eval" / "metrics.json")
    return {"train": run_summary(run), "eval": {"metrics": evaluated["metrics"],
                                                "provenance": evaluated["provenance"]}}


# ---- the plan ----------------------------------------------------------------------------------

def trajbench_train(s: Scale, data: Path, work: Path, out: Path, dry: bool,
                    extra: tuple[str, ...] = ()) -> list[str]:
    """``trajbench train`` arguments (after ``-m``) of the check's 1-epoch DGFNet run."""
    args = ["trajbench", "train", "--predictor", "dgfnet", "--dataset", "synthetic", "--root",
            str(data / "av1"), "--seed", "0", "--epochs", "1", "--out", str(out), "--workdir",
            str(work), "--cache", str(work / "cache"), "--device", s.device, "--no-progress",
            *extra]
    if dry:
        args += ["--threads", "1", "--workers", "0", *tiny_sets()]
    return args


def tiny_sets() -> list[str]:
    return [a for k, v in TINY_DGFNET.items() for a in ("--set", f"{k}={v}")]


def plan(dry: bool, work: Path, results: Path, device_tests_k: str | None) -> list[Part]:
    """Every part of the check, in order (module docstring)."""
    cpus = len(os.sched_getaffinity(0))
    s = scale(dry, cpus)
    data, runs = work / "data", work / "runs"
    synth = [(f"{fmt} {split}", [PY, "-m", "trajbench", "data", "synth", "--format", fmt,
                                 "--out", str(data / fmt), "--scenes", str(n), "--seed", "0",
                                 "--split", split, "--workers", str(s.synth_workers)])
             for fmt, split, n in (("av1", "train", s.train_scenes),
                                   ("av1", "val", s.val_scenes))]
    parts = [Part("data", "synthetic AV1 train and val scenes", synth,
                  s.timeouts["data"], result=lambda _: data_counts(data))]

    pytest = [PY, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/device"]
    if not dry:
        parts.append(Part("device_tests", "the device test suite on the real GPU",
                          [("pytest", pytest)], s.timeouts["device_tests"],
                          env={"TRAJBENCH_TEST_DEVICE": "cuda"}, result=pytest_summary))
    elif device_tests_k:
        parts.append(Part("device_tests", f"the device suite's -k {device_tests_k!r} on the "
                          "virtual device (dry run)", [("pytest", [*pytest, "-k",
                                                                    device_tests_k])],
                          s.timeouts["device_tests"], result=pytest_summary))
    else:
        parts.append(Part("device_tests", "the device test suite", [], 0, skip=(
            "dry run: TRAJBENCH_TEST_DEVICE=cuda needs a CUDA device; on the CPU the suite "
            "runs on the virtual device in the ordinary test run (python -m pytest "
            "tests/device); --device-tests-k EXPR runs a subset here")))

    for batch in (16, 32):
        out = results / f"speed_b{batch}.json"
        cmd = [PY, str(BENCH / "dgfnet_speed.py"), "--json", str(out), "--device", s.device,
               "--batch-size", str(batch), "--precision", "tf32,bf16"]
        cmd += (["--repeats", "1", "--threads", "1", "--size-scale", "0.2", *tiny_sets()]
                if dry else ["--repeats", "5"])
        parts.append(Part(f"speed_b{batch}", f"dgfnet_speed.py fp32/tf32/bf16 at batch {batch}",
                          [("dgfnet_speed", cmd)], s.timeouts[f"speed_b{batch}"],
                          result=json_file(out)))

    loader_json = results / "loader.json"
    cmd = [PY, str(BENCH / "loader_throughput.py"), "--data", str(data), "--cache",
           str(work / "cache"), "--device", s.device, "--json", str(loader_json)]
    if dry:
        cmd += ["--smoke"]
    else:
        workers = [w for w in (0, 1, 2, 4, 8) if w <= max(1, cpus - 1)]
        cmd += ["--scenes", str(s.train_scenes), "--workers", ",".join(map(str, workers)),
                "--batch-sizes", "16,32", "--with-rpe", "--no-rpe", "--markdown",
                str(results / "loader.md")]
    parts.append(Part("loader", "loader_throughput.py (AV1, AV2) beside the training step",
                      [("loader_throughput", cmd)], s.timeouts["loader"], needs=("data",),
                      result=json_file(loader_json)))

    run = runs / "dgfnet"
    evaluate = [PY, "-m", "trajbench", "eval", "--run", str(run), "--split", "val", "--out",
                str(run / "eval"), "--cache", str(work / "cache"), "--device", s.device,
                "--no-progress"] + (["--threads", "1"] if dry else [])
    train = [PY, "-m", *trajbench_train(s, data, work, run, dry,
                                        ("--batch-size", str(s.train_batch)))]
    parts.append(Part("train_eval", "1-epoch trajbench train + eval of dgfnet",
                      [("train", train), ("eval", evaluate)], s.timeouts["train_eval"],
                      needs=("data",), result=lambda _: train_eval_result(run)))

    ddp_run = runs / "ddp"
    ddp = [PY, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "1", "-m",
           *trajbench_train(s, data, work, ddp_run, dry,
                            ("--batch-size", str(s.ddp_batch), "--limit-train",
                             str(s.ddp_scenes), "--limit-val", str(s.val_scenes)))]
    parts.append(Part("ddp_train", "1-epoch torch.distributed.run training, 1 process",
                      [("torchrun", ddp)], s.timeouts["ddp_train"], needs=("data",),
                      result=lambda _: run_summary(ddp_run)))
    for part in parts:
        part.env = {**s.extra_env, **part.env}
    return parts


# ---- running -----------------------------------------------------------------------------------

_RUNNING: set[subprocess.Popen] = set()
_LOCK = threading.Lock()


def progress(text: str) -> None:
    print(f"[gpu_check] {text}", file=sys.stderr, flush=True)


def run_step(argv: list[str], timeout: float, env: dict[str, str]) -> tuple[int, str, bool]:
    """``(rc, output, timed_out)`` of `argv` (stdout and stderr together) in its own process
    group, which is killed when `timeout` passes (rc 124 then)."""
    proc = subprocess.Popen(argv, cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1", **env},
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            errors="replace", start_new_session=True)
    with _LOCK:
        _RUNNING.add(proc)
    try:
        out, _ = proc.communicate(timeout=max(timeout, 1.0))
        return proc.returncode, out, False
    except subprocess.TimeoutExpired:
        kill_group(proc)
        out, _ = proc.communicate()
        return 124, out or "", True
    finally:
        with _LOCK:
            _RUNNING.discard(proc)


def kill_group(proc: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)


def run_part(part: Part, deadline: float, blocked: str | None) -> dict[str, Any]:
    """Run `part` (unless `blocked` says why not) and return its record for the JSON."""
    record: dict[str, Any] = {"what": part.what, "commands": [shlex.join(a) for _, a in
                                                              part.steps]}
    if part.env:
        record["env"] = part.env
    if part.skip or blocked:
        progress(f"{part.name}: skipped ({part.skip or blocked})")
        return {**record, "status": "skipped", "rc": None, "reason": part.skip or blocked,
                "on_purpose": part.skip is not None}
    timeout = min(part.timeout_s, deadline - time.monotonic())
    if timeout < MIN_PART_S:
        reason = f"out of the time budget ({max(timeout, 0):.0f} s left)"
        progress(f"{part.name}: skipped ({reason})")
        return {**record, "status": "skipped", "rc": None, "reason": reason, "on_purpose": False}
    progress(f"{part.name}: {part.what} (timeout {timeout:.0f} s)")
    start = time.monotonic()
    steps, rc, timed_out, outputs = [], 0, False, []
    for label, argv in part.steps:
        t0 = time.monotonic()
        rc, out, timed_out = run_step(argv, start + timeout - t0, part.env)
        steps.append({"step": label, "rc": rc, "wall_s": round(time.monotonic() - t0, 3)})
        outputs.append(f"--- {label} (rc {rc})\n{out}")
        if rc != 0:
            break
    wall = time.monotonic() - start
    text = "\n".join(outputs)
    record.update(status="timeout" if timed_out else ("ok" if rc == 0 else "failed"), rc=rc,
                  timed_out=timed_out, wall_s=round(wall, 3), timeout_s=round(timeout, 1),
                  steps=steps, output_tail=text[-TAIL_CHARS:])
    if part.result is not None and (rc == 0 or part.name == "device_tests"):
        try:
            record["result"] = part.result(text)
        except (OSError, ValueError, KeyError) as exc:
            record["result_error"] = f"{type(exc).__name__}: {exc}"
    progress(f"{part.name}: {record['status']} (rc {rc}) in {wall:.1f} s")
    return record


def run_all(parts: list[Part], budget: float, jobs: int,
            on_done: Callable[[str, dict[str, Any]], None]) -> dict[str, dict[str, Any]]:
    """Every part, at most `jobs` at a time, in order among those whose prerequisites (the
    selected parts they need) are done; a part whose prerequisite did not pass is skipped.
    `on_done` sees each record as it is made."""
    deadline = time.monotonic() + budget
    selected = {p.name for p in parts}
    records: dict[str, dict[str, Any]] = {}
    pending = list(parts)
    running: dict[Future, Part] = {}
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        while pending or running:
            for part in list(pending):
                if len(running) >= jobs:
                    break
                needs = [n for n in part.needs if n in selected]
                if any(n not in records for n in needs):
                    continue
                failed = [n for n in needs if records[n]["status"] != "ok"]
                blocked = f"needs {failed[0]}, which did not pass" if failed else None
                pending.remove(part)
                running[pool.submit(run_part, part, deadline, blocked)] = part
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                part = running.pop(future)
                records[part.name] = future.result()
                on_done(part.name, records[part.name])
    return records


# ---- the report --------------------------------------------------------------------------------

def driver_version() -> str | None:
    """The NVIDIA driver's version (``nvidia-smi``, else ``/proc/driver/nvidia/version``)."""
    with contextlib.suppress(OSError, subprocess.SubprocessError):
        out = subprocess.run(["nvidia-smi", "--query-gpu=driver_version",
                              "--format=csv,noheader"], capture_output=True, text=True,
                             timeout=30, check=True).stdout.strip()
        if out:
            return out.splitlines()[0]
    with contextlib.suppress(OSError):
        text = Path("/proc/driver/nvidia/version").read_text()
        found = re.search(r"Kernel Module\s+(\S+)", text)
        return found.group(1) if found else text.splitlines()[0]
    return None


def shm_mib() -> float | None:
    """The size of ``/dev/shm``, where DataLoader workers hand their batches over (a container's
    64 MiB default is too small for several workers' prefetched RPE batches)."""
    try:
        st = os.statvfs("/dev/shm")
    except OSError:
        return None
    return st.f_blocks * st.f_frsize / 2**20


def environment(cuda: bool) -> dict[str, Any]:
    """The machine: CPU, torch, and (with `cuda`) the GPU and its driver."""
    env: dict[str, Any] = {
        "python": platform.python_version(), "platform": platform.platform(),
        "torch": torch.__version__, "torch_cuda": torch.version.cuda,
        "cuda_available": torch.cuda.is_available(), "cpu": cpu_info().to_dict(),
        "cpu_count": os.cpu_count(), "cpu_affinity": len(os.sched_getaffinity(0)),
        "shm_mib": shm_mib(),
    }
    if cuda:
        props = torch.cuda.get_device_properties(0)
        free, total = torch.cuda.mem_get_info(0)
        env["gpu"] = {"name": props.name, "capability": f"{props.major}.{props.minor}",
                      "total_memory_mib": props.total_memory / 2**20,
                      "free_memory_mib": free / 2**20, "mem_get_info_total_mib": total / 2**20,
                      "multiprocessors": props.multi_processor_count,
                      "device_count": torch.cuda.device_count(), "driver": driver_version(),
                      "cudnn": torch.backends.cudnn.version(),
                      "bf16_supported": torch.cuda.is_bf16_supported()}
    return env


def overall(records: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """``status`` ok when every part passed or was left out on purpose; the rcs, the others."""
    bad = [n for n, r in records.items()
           if not (r["status"] == "ok" or (r["status"] == "skipped" and r.get("on_purpose")))]
    return {"status": "failed" if bad else "ok", "failed_parts": bad,
            "part_rcs": {n: r["rc"] for n, r in records.items()}}


def write_json(path: Path, report: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(report, indent=2, default=str) + "\n")
    tmp.replace(path)


@contextlib.contextmanager
def work_folder(path: str | None, keep: bool) -> Iterator[Path]:
    if path is not None:
        Path(path).mkdir(parents=True, exist_ok=True)
        yield Path(path).resolve()
    elif keep:
        yield Path(tempfile.mkdtemp(prefix="gpu-check-"))
    else:
        with tempfile.TemporaryDirectory(prefix="gpu-check-") as tmp:
            yield Path(tmp)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--json", default="gpu_check.json", help="the report (gpu_check.json)")
    p.add_argument("--dry-run", action="store_true",
                   help="the same parts on the CPU at smoke size (under a minute)")
    p.add_argument("--workdir", help="data, caches, runs and part results (default: a "
                   "temporary folder, removed afterwards)")
    p.add_argument("--keep", action="store_true", help="keep the temporary work folder")
    p.add_argument("--parts", help=f"a comma-separated subset of {', '.join(PART_NAMES)}")
    p.add_argument("--budget", type=float, help="seconds for all parts (470; dry run 110)")
    p.add_argument("--jobs", type=int, help="parts at a time (1; dry run 2)")
    p.add_argument("--device-tests-k", metavar="EXPR",
                   help="dry run: run `pytest tests/device -k EXPR` instead of skipping it")
    args = p.parse_args(argv)
    args.budget = args.budget if args.budget is not None else (110.0 if args.dry_run else 470.0)
    args.jobs = args.jobs if args.jobs is not None else (2 if args.dry_run else 1)
    if not (args.budget > 0 and math.isfinite(args.budget)):
        p.error(f"--budget: expected seconds > 0, got {args.budget}")
    if args.jobs < 1:
        p.error(f"--jobs: expected an integer >= 1, got {args.jobs}")
    if args.parts is not None:
        chosen = [x.strip() for x in args.parts.split(",") if x.strip()]
        bad = [x for x in chosen if x not in PART_NAMES]
        if bad or not chosen:
            p.error(f"--parts: unknown {', '.join(bad) or 'empty list'}; choose from "
                    f"{', '.join(PART_NAMES)}")
        args.parts = chosen
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    cuda = torch.cuda.is_available()
    if not args.dry_run and not cuda:
        print("gpu_check: no CUDA device here (torch.cuda.is_available() is False); use "
              "--dry-run for the CPU smoke run", file=sys.stderr)
        return 2
    out = Path(args.json).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with work_folder(args.workdir, args.keep) as work:
        results = work / "results"
        results.mkdir(parents=True, exist_ok=True)
        parts = plan(args.dry_run, work, results, args.device_tests_k)
        if args.parts is not None:
            parts = [p for p in parts if p.name in args.parts]
        report: dict[str, Any] = {
            "benchmark": "gpu_check", "dry_run": args.dry_run,
            "started": datetime.now(UTC).isoformat(timespec="seconds"),
            "revision": git_revision(), "environment": environment(False),
            "settings": {"budget_s": args.budget, "jobs": args.jobs, "workdir": str(work),
                         "parts": [p.name for p in parts]},
            "status": "running", "parts": {},
        }
        write_json(out, report)

        def done(name: str, record: dict[str, Any]) -> None:
            with _LOCK:
                report["parts"][name] = record
                write_json(out, report)

        try:
            records = run_all(parts, args.budget, args.jobs, done)
        finally:
            with _LOCK:
                for proc in list(_RUNNING):  # interrupted: our own children's groups
                    kill_group(proc)
        report["parts"] = {p.name: records[p.name] for p in parts}
        if cuda and not args.dry_run:  # after the parts: no CUDA context of ours beside theirs
            report["environment"] = environment(True)
        report.update(overall(report["parts"]), wall_s=round(time.monotonic() - t0, 3))
        write_json(out, report)
    for name, r in report["parts"].items():
        wall = f"{r['wall_s']:.1f} s" if "wall_s" in r else "-"
        print(f"{name:13s} {r['status']:8s} rc {r['rc']!s:5s} {wall:>8s}  "
              f"{r.get('reason', '')}")
    print(f"{report['status']} in {report['wall_s']:.1f} s: {out}")
    return 0 if report["status"] == "ok" else 1


if __name__ == "__main__":
    sys.exit(main())
