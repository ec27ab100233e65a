"""Leaderboard-scale benchmark of the whole CLI chain: wall time and peak memory of every stage.

Reproduce (hours at 24,984 scenes; resumable: after an interruption run the same command again)::

    nohup python benchmarks/leaderboard_scale.py --workdir /work/lb --scenes 1000 4000 24984 > lb.log 2>&1 &

Every stage runs as a subprocess of the real CLI (``python -m trajbench ...``). For each N in
``--scenes``, on a synthetic AV2-format **val** split read through the real AV2 adapter
(``--dataset av2``), in ``W/<N>/``:

1. ``data synth --format av2 --split val`` (``--workers``, ``--seed``) into ``data/``;
2. ``preprocess --dataset av2`` into ``cache/``;
3. ``eval --predictor constant_velocity`` x ``--members`` (``--cache cache``), member m with
   the predictor's default speed factors times ``0.9 + 0.05 m``, into ``member<m>/``; checked
   to reuse the cache: no shard written, rebuilt or removed (eval resumes the preprocessed
   cache, which rewrites its ``index.json`` / ``config.json`` with the same content);
4. ``ensemble`` of the members into ``ensemble/``;
5. ``submit --format av2 --root --split val`` into ``submission.parquet``;
6. ``score --predictions ensemble`` into ``score.json``;
7. ``score --submission submission.parquet`` into ``score_submission.json``, whose
   ``brier_min_fde_k6`` / ``min_fde_k6`` must equal step 6's within 1e-9.

Then a test-shaped split (history only, as the AV2 test set ships) of ``--test-scenes`` scenes
in ``W/test-<N>/``: synth, preprocess, eval (a store; the CLI prints that there are no metrics
and writes no ``metrics.json``: checked), ensemble, submit.

Measures of every stage (every eval member separately, then their max and mean):

* ``wall s``: wall-clock seconds from spawn to exit of the CLI process.
* ``peak RSS largest process``: ``ru_maxrss`` of ``os.wait4(pid, 0)`` for the spawned CLI
  process (KiB on Linux, shown in MiB): the largest peak resident set of any *single* process
  among that process and those of its descendants that were waited for (worker pools that are
  joined); the maximum, not the sum. Linux counts shared pages in each process's RSS, and at
  ``exec`` records the spawning parent's RSS into the child's peak, so the figure is at least
  this script's own RSS at the spawn (kept small: this script imports neither torch nor numpy;
  its peak so far is recorded as ``parent_rss_mib``).
* ``peak RSS tree``: the largest sum of ``VmRSS`` (``/proc/<pid>/status``) over the process
  and all its live descendants (found through ``/proc/*/stat`` parent ids), sampled every
  ``--sample-interval`` s in a background thread: shared pages count once per process, and a
  peak shorter than the interval can be missed, so it can read below the largest-process figure
  (a sample scans ``/proc``: ~2 ms on a machine of ~100 processes).
* ``output MiB``: disk space of the files the stage wrote (allocated blocks, as ``du``).

Growth: for consecutive scales, (time ratio) / (scenario ratio) (1.0 = linear) and the RSS ratio
per stage (eval: mean run time, largest RSS). A stage is flagged when its ratio at the largest
scale exceeds 1.3x linear or its peak RSS at the largest scale is >= 2 GiB (the targets: every
stage under 2 GiB at 24,984 scenes and 5 members, time(24,984) / time(4,000) within 1.3x of
linear).

Resumable: ``W/state.json`` (written atomically) holds every finished stage's measures; a
restart skips them (a stage whose output exists but is not recorded is re-run from scratch, and
so is every later stage of its chain). Unless ``--keep``, a finished scale's data, cache and
stores are deleted (the logs, the score JSON and the state stay). A failing stage prints its
stderr tail and exits 1. Exit 2: refused (dirty tree without ``--allow-dirty``, a state of other
settings); exit 3: the chain ran but a correctness check failed (score parity, cache reuse, test
metrics).
"""  # noqa: E501

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import hashlib
import importlib.metadata
import json
import os
import resource
import shlex
import shutil
import signal
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

REPO = Path(__file__).resolve().parents[1]
STATE_FORMAT = "trajbench-leaderboard-scale-state/1"
VAL_STAGES = ("synth", "preprocess", "eval", "ensemble", "submit", "score", "score_submission")
TEST_STAGES = ("synth", "preprocess", "eval", "ensemble", "submit")
#: constant_velocity's default speed factors (ConstantVelocityConfig.speed_factors)
DEFAULT_SPEED_FACTORS = (1.0, 1.0, 1.0, 0.75, 1.25, 0.3)
PREDICTOR = "constant_velocity"
PARITY_KEYS = ("brier_min_fde_k6", "min_fde_k6")
PARITY_TOL = 1e-9
TIME_TARGET = 1.3
RSS_TARGET_MIB = 2048.0
TARGET_SCENES = 24984
TARGET_MEMBERS = 5
STAGE_LABELS = {"score_submission": "score --submission"}


class StageFailed(Exception):
    """A CLI stage exited non-zero (or its output failed a check that makes the rest pointless)."""


# ---- measuring one subprocess ----------------------------------------------------------------

def _children() -> dict[int, list[int]]:
    """Parent pid -> child pids, from ``/proc/*/stat``."""
    kids: dict[int, list[int]] = {}
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/stat", "rb") as f:
                data = f.read()
            ppid = int(data[data.rindex(b")") + 2:].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        kids.setdefault(ppid, []).append(int(entry.name))
    return kids


def _vm_rss_kib(pid: int) -> int:
    """``VmRSS`` of `pid` in KiB (0 when it is gone or a zombie)."""
    try:
        with open(f"/proc/{pid}/status", "rb") as f:
            for line in f:
                if line.startswith(b"VmRSS:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return 0


def tree_rss_kib(root: int) -> int:
    """Summed ``VmRSS`` of `root` and all its live descendants, KiB."""
    kids, total, todo, seen = _children(), 0, [root], set()
    while todo:
        pid = todo.pop()
        if pid in seen:
            continue
        seen.add(pid)
        total += _vm_rss_kib(pid)
        todo.extend(kids.get(pid, ()))
    return total


class TreeSampler(threading.Thread):
    """Samples `tree_rss_kib` of a process every `interval` s until `stop`; keeps the peak."""

    def __init__(self, pid: int, interval: float) -> None:
        super().__init__(daemon=True)
        self.pid, self.interval = pid, interval
        self.peak_kib, self.samples = 0, 0
        self._stop_event = threading.Event()

    def run(self) -> None:
        while True:
            self.peak_kib = max(self.peak_kib, tree_rss_kib(self.pid))
            self.samples += 1
            if self._stop_event.wait(self.interval):
                return

    def stop(self) -> None:
        self._stop_event.set()
        self.join()


def self_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_measured(argv: list[str], stdout: Path, stderr: Path, interval: float) -> dict[str, Any]:
    """Run `argv` (output to the two files), measuring wall time, ru_maxrss and the tree's RSS."""
    parent_rss = self_rss_mib()
    with open(stdout, "wb") as out, open(stderr, "wb") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                cwd=REPO, start_new_session=True)
        sampler = TreeSampler(proc.pid, interval)
        sampler.start()
        try:
            _, status, usage = os.wait4(proc.pid, 0)
        except BaseException:
            with contextlib.suppress(OSError):
                os.killpg(proc.pid, signal.SIGTERM)
            proc.wait()
            raise
        finally:
            sampler.stop()
        wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    return {"rc": proc.returncode, "wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime,
            "rss_mib": usage.ru_maxrss / 1024, "tree_rss_mib": sampler.peak_kib / 1024,
            "tree_samples": sampler.samples, "parent_rss_mib": parent_rss}


def size_mib(paths: Iterable[Path]) -> float:
    """Disk space of the files under `paths` (files or folders; allocated blocks, as ``du``)."""
    total = 0
    for path in paths:
        if path.is_file():
            total += path.stat().st_blocks * 512
        elif path.is_dir():
            for folder, _, files in os.walk(path):
                for name in files:
                    with contextlib.suppress(OSError):
                        total += os.lstat(os.path.join(folder, name)).st_blocks * 512
    return total / 2**20


def cache_snapshot(cache: Path) -> dict[str, tuple[int, int, str]]:
    """Every file of a cache root but lock files: relative path -> (size, mtime_ns, digest);
    the digest (sha1 of the content) only for the small files outside ``shards/``."""
    snap: dict[str, tuple[int, int, str]] = {}
    for folder, _, files in os.walk(cache):
        for name in files:
            if name.endswith(".lock"):
                continue
            path = Path(folder, name)
            st = path.stat()
            digest = "" if "shards" in path.parts else hashlib.sha1(path.read_bytes()).hexdigest()
            snap[str(path.relative_to(cache))] = (st.st_size, st.st_mtime_ns, digest)
    return snap


def cache_changes(before: dict[str, tuple[int, int, str]],
                  after: dict[str, tuple[int, int, str]]) -> tuple[list[str], list[str]]:
    """(files added, removed or changed: a shard's size or mtime, another file's content;
    files outside ``shards/`` rewritten with the same content)."""
    changed, rewritten = [], []
    for key in sorted(before.keys() | after.keys()):
        a, b = before.get(key), after.get(key)
        if a is None or b is None or a[0] != b[0] or a[2] != b[2] or (not a[2] and a[1] != b[1]):
            changed.append(key)
        elif a[1] != b[1]:
            rewritten.append(key)
    return changed, rewritten


def tail(path: Path, lines: int) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return ""
    return "\n".join(text.splitlines()[-lines:])


# ---- the plan ---------------------------------------------------------------------------------

def member_factor(m: int) -> float:
    """Member m's multiplier of the default speed factors: 0.9, 0.95, 1.0, 1.05, 1.1, ..."""
    return round(0.9 + 0.05 * m, 4)


def member_speed_factors(m: int) -> list[float]:
    return [round(s * member_factor(m), 6) for s in DEFAULT_SPEED_FACTORS]


@dataclass(frozen=True)
class Chain:
    split: str  # val or test
    scenes: int
    folder: Path

    @property
    def key(self) -> str:
        return f"{self.split}-{self.scenes}"

    @property
    def label(self) -> str:
        return f"{self.split} N={self.scenes}"

    @property
    def stages(self) -> tuple[str, ...]:
        return VAL_STAGES if self.split == "val" else TEST_STAGES


@dataclass(frozen=True)
class Step:
    key: str  # stage, or eval.<m>
    stage: str
    argv: list[str]  # after ``python -m trajbench``
    outputs: list[Path]
    member: int | None = None


def plan(chain: Chain, members: int, workers: int, seed: int) -> list[Step]:
    """The steps of `chain`, in order."""
    f, split = chain.folder, chain.split
    data, cache, ensemble, submission = f / "data", f / "cache", f / "ensemble", \
        f / "submission.parquet"
    where = ["--dataset", "av2", "--root", str(data), "--split", split]
    steps = [
        Step("synth", "synth", ["data", "synth", "--format", "av2", "--out", str(data),
                                "--scenes", str(chain.scenes), "--split", split,
                                "--workers", str(workers), "--seed", str(seed), "--no-progress"],
             [data / split]),
        Step("preprocess", "preprocess", ["preprocess", *where, "--out", str(cache),
                                          "--workers", str(workers), "--no-progress"], [cache]),
    ]
    for m in range(members):
        factors = json.dumps(member_speed_factors(m), separators=(",", ":"))
        steps.append(Step(f"eval.{m}", "eval", [
            "eval", "--predictor", PREDICTOR, *where, "--cache", str(cache),
            "--out", str(f / f"member{m}"), "--set", f"speed_factors={factors}",
            "--no-progress"], [f / f"member{m}"], member=m))
    stores = [str(f / f"member{m}") for m in range(members)]
    steps.append(Step("ensemble", "ensemble", ["ensemble", "--predictions", *stores,
                                               "--out", str(ensemble), "--no-progress"],
                      [ensemble]))
    steps.append(Step("submit", "submit", [
        "submit", "--predictions", str(ensemble), "--format", "av2", "--out", str(submission),
        "--root", str(data), "--split", split, "--dataset", "av2", "--no-progress"],
        [submission]))
    if split == "val":
        steps.append(Step("score", "score", ["score", "--predictions", str(ensemble), *where,
                                             "--json", str(f / "score.json"), "--no-progress"],
                          [f / "score.json"]))
        steps.append(Step("score_submission", "score_submission", [
            "score", "--submission", str(submission), *where,
            "--json", str(f / "score_submission.json"), "--no-progress"],
            [f / "score_submission.json"]))
    return steps


def heavy_outputs(chain: Chain, members: int) -> list[Path]:
    """What a finished chain's clean-up deletes (data, cache, stores, submission)."""
    f = chain.folder
    return [f / "data", f / "cache", *(f / f"member{m}" for m in range(members)),
            f / "ensemble", f / "submission.parquet"]


def remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


# ---- state ------------------------------------------------------------------------------------

def now() -> str:
    return dt.datetime.now().astimezone().isoformat(timespec="seconds")


def write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(text)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


class State:
    """``W/state.json``: settings, invocations and every finished step's measures."""

    def __init__(self, path: Path, config: dict[str, Any]) -> None:
        self.path = path
        if path.exists():
            self.data: dict[str, Any] = json.loads(path.read_text())
            if self.data.get("format") != STATE_FORMAT:
                refuse(f"{path} is not a {STATE_FORMAT} state file")
            if self.data["config"] != config:
                refuse(f"{path} was made with other settings ({self.data['config']}; now "
                       f"{config}): use another --workdir")
        else:
            self.data = {"format": STATE_FORMAT, "created": now(), "config": config,
                         "invocations": [], "baseline": None, "chains": {}}

    def save(self) -> None:
        write_atomic(self.path, json.dumps(self.data, indent=1) + "\n")

    def chain(self, chain: Chain) -> dict[str, Any]:
        return self.data["chains"].setdefault(chain.key, {
            "split": chain.split, "scenes": chain.scenes, "folder": str(chain.folder),
            "steps": {}, "done": False, "cleaned": False})


# ---- environment ------------------------------------------------------------------------------

def git(*args: str) -> str | None:
    try:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True,
                              check=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        return None


def revision(ignore: Iterable[Path]) -> tuple[str, bool | None]:
    """``git rev-parse --short HEAD`` and whether tracked files differ from it (`ignore`d paths,
    this benchmark's own results, left out); dirty None when git cannot tell."""
    rev = (git("rev-parse", "--short", "HEAD") or "unknown").strip()
    status = git("status", "--porcelain", "--untracked-files=no")
    if status is None:
        return rev, None
    skip = set()
    for path in ignore:
        with contextlib.suppress(ValueError):
            skip.add(str(path.resolve().relative_to(REPO)))
    changed = [line[3:].split(" -> ")[-1] for line in status.splitlines() if line.strip()]
    return rev, any(p not in skip for p in changed)


def cpuinfo() -> tuple[str, list[str]]:
    """CPU model name and its avx512* / amx* flags (``/proc/cpuinfo``)."""
    model, flags = "unknown", list[str]()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and model == "unknown":
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = sorted(f for f in value.split() if f.startswith(("avx512", "amx")))
    return model, flags


def ram_gib() -> float | None:
    with contextlib.suppress(OSError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) / 2**20
    return None


def version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def torch_facts() -> dict[str, Any]:
    """torch's CPU capability and thread count, asked in a subprocess (this one stays lean)."""
    code = ("import json, torch; print(json.dumps({'capability': "
            "torch.backends.cpu.get_cpu_capability(), 'threads': torch.get_num_threads()}))")
    try:
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             check=True, timeout=300).stdout
        return dict(json.loads(out.strip().splitlines()[-1]))
    except (OSError, subprocess.SubprocessError, ValueError, IndexError):
        return {"capability": "unknown", "threads": None}


def environment() -> dict[str, Any]:
    model, flags = cpuinfo()
    return {"cpu_model": model, "cpu_count": os.cpu_count(),
            "cpu_affinity": len(os.sched_getaffinity(0)), "cpu_flags_avx512_amx": flags,
            "ram_gib": ram_gib(), "python": sys.version.split()[0],
            "torch": version("torch"), "pyarrow": version("pyarrow"), "av2": version("av2"),
            "pythondontwritebytecode": bool(os.environ.get("PYTHONDONTWRITEBYTECODE")),
            **{f"torch_{k}": v for k, v in torch_facts().items()}}


def disk_free_gib(path: Path) -> float:
    return shutil.disk_usage(path).free / 2**30


# ---- running ----------------------------------------------------------------------------------

def progress(text: str) -> None:
    print(f"{dt.datetime.now():%Y-%m-%d %H:%M:%S} | {text}", flush=True)


def refuse(message: str) -> NoReturn:
    print(f"leaderboard_scale: {message}", file=sys.stderr, flush=True)
    raise SystemExit(2)


def display(argv: list[str]) -> str:
    return shlex.join(["python", "-m", "trajbench", *argv])


def step_label(step: Step, members: int) -> str:
    if step.member is not None:
        return f"eval member {step.member + 1}/{members}"
    return STAGE_LABELS.get(step.stage, step.stage)


def measured_line(m: dict[str, Any]) -> str:
    return (f"{m['wall_s']:.2f} s, peak RSS {m['rss_mib']:.0f} MiB (tree {m['tree_rss_mib']:.0f}"
            f" MiB), output {m['output_mib']:.1f} MiB")


class Runner:
    def __init__(self, args: argparse.Namespace, state: State, rev: str, dirty: bool | None):
        self.args, self.state, self.rev, self.dirty = args, state, rev, dirty
        self.stages = set(args.stages)

    def command(self, argv: list[str]) -> list[str]:
        return [sys.executable, "-m", "trajbench", *argv]

    def baseline(self) -> None:
        """``python -m trajbench list`` once: the start-up cost in every stage's time and RSS."""
        if self.state.data.get("baseline"):
            return
        logs = self.args.workdir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        progress("baseline: python -m trajbench list | start")
        m = run_measured(self.command(["list"]), logs / "baseline.out", logs / "baseline.err",
                         self.args.sample_interval)
        if m["rc"] != 0:
            self.fail("baseline", m, logs / "baseline.out", logs / "baseline.err")
        m.update(command=display(["list"]), output_mib=0.0, finished=now())
        self.state.data["baseline"] = m
        self.state.save()
        progress(f"baseline: python -m trajbench list | done {measured_line(m)}")

    def fail(self, label: str, m: dict[str, Any], out: Path, err: Path,
             why: str | None = None) -> NoReturn:
        progress(f"{label} | FAILED (exit {m.get('rc')}) after {m.get('wall_s', 0):.1f} s"
                 + (f": {why}" if why else ""))
        print(f"--- stderr tail ({err}) ---\n{tail(err, 40)}\n--- stdout tail ({out}) ---\n"
              f"{tail(out, 15)}\n---", flush=True)
        raise StageFailed(label)

    def run_chain(self, chain: Chain) -> None:
        rec = self.state.chain(chain)
        members = self.args.members
        steps = plan(chain, members, self.args.workers, self.args.seed)
        if rec["done"]:
            if not rec["cleaned"] and not self.args.keep:
                self.clean(chain, rec)
            progress(f"{chain.label} | all stages recorded: skipped")
            return
        # the first step not recorded (or whose output is gone) and every later one run again
        valid = True
        for step in steps:
            valid = valid and step.key in rec["steps"] and all(p.exists() for p in step.outputs)
            if not valid:
                rec["steps"].pop(step.key, None)
                if step.key == "score_submission":
                    rec.pop("parity", None)
        self.state.save()
        chain.folder.mkdir(parents=True, exist_ok=True)
        self.check_disk(chain, rec)
        for step in steps:
            label = f"{chain.label} | {step_label(step, members)}"
            if step.key in rec["steps"]:
                progress(f"{label} | recorded: skipped")
                continue
            if step.stage not in self.stages:
                progress(f"{label} | not in --stages: left out")
                continue
            rec["steps"][step.key] = self.run_step(chain, step, label)
            if step.key == "score_submission":
                rec["parity"] = parity(chain.folder)
            self.state.save()
        if all(s.key in rec["steps"] for s in steps):
            rec["done"], rec["finished"] = True, now()
            self.state.save()
            progress(f"{chain.label} | chain done")
            if not self.args.keep:
                self.clean(chain, rec)

    def check_disk(self, chain: Chain, rec: dict[str, Any]) -> None:
        """Print the free disk; refuse when earlier chains' size per scene says it won't fit."""
        free = disk_free_gib(chain.folder)
        rec.setdefault("disk_free_gib_at_start", free)
        per_scene = [sum(m["output_mib"] for m in c["steps"].values()) / c["scenes"]
                     for c in self.state.data["chains"].values() if c.get("done")]
        need = None
        if per_scene:  # what the chain will hold at its largest, less what it holds already
            need = max(per_scene) * chain.scenes / 1024 - size_mib([chain.folder]) / 1024
        line = f"{chain.label} | disk free {free:.1f} GiB"
        if need is not None:
            line += f", the chain needs about {max(need, 0):.1f} GiB more (from the chains done)"
        progress(line)
        if need is not None and need > free:
            progress(f"{chain.label} | FAILED: not enough disk")
            raise StageFailed("disk")

    def run_step(self, chain: Chain, step: Step, label: str) -> dict[str, Any]:
        for path in step.outputs:  # a stale, unrecorded output: start from scratch
            remove(path)
        logs = chain.folder / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        out, err = logs / f"{step.key}.out", logs / f"{step.key}.err"
        cache = chain.folder / "cache"
        before = cache_snapshot(cache) if step.stage == "eval" else None
        progress(f"{label} | start: {display(step.argv)}")
        m = run_measured(self.command(step.argv), out, err, self.args.sample_interval)
        if m["rc"] != 0:
            self.fail(label, m, out, err)
        m.update(command=display(step.argv), output_mib=size_mib(step.outputs), finished=now(),
                 revision=self.rev, dirty=self.dirty)
        if before is not None:
            m.update(eval_checks(chain, step, before, cache, out))
        if step.stage == "score_submission":
            p = parity(chain.folder)
            if p is None:
                self.fail(label, m, out, err, "score JSON without the parity metrics")
        progress(f"{label} | done {measured_line(m)}")
        return m

    def clean(self, chain: Chain, rec: dict[str, Any]) -> None:
        for path in heavy_outputs(chain, self.args.members):
            remove(path)
        rec["cleaned"] = True
        self.state.save()
        progress(f"{chain.label} | data, cache and stores deleted (--keep keeps them)")


def eval_checks(chain: Chain, step: Step, before: dict[str, tuple[int, int, str]],
                cache: Path, stdout: Path) -> dict[str, Any]:
    """Whether eval reused the cache (no shard written, rebuilt or removed), and (test split)
    that it wrote a store and no metrics."""
    changed, rewritten = cache_changes(before, cache_snapshot(cache))
    lines = stdout.read_text(errors="replace").splitlines()
    folder = step.outputs[0]
    checks: dict[str, Any] = {
        "cache_reused": bool(before) and not changed,
        "cache_files_changed": changed[:20],
        "cache_files_rewritten_identical": rewritten[:20],
        "cache_lines": [x for x in lines if any(w in x for w in ("cache", "shard", "preprocess"))],
        "metrics_json": (folder / "metrics.json").exists(),
        "store": (folder / "predictions.parquet").exists(),
    }
    if chain.split != "val":
        checks["no_metrics_line"] = next((x for x in lines if x.startswith("no metrics")), None)
    return checks


def parity(folder: Path) -> dict[str, Any] | None:
    """score vs score --submission on `PARITY_KEYS` (None when a value is missing)."""
    try:
        store = json.loads((folder / "score.json").read_text())["metrics"]
        sub = json.loads((folder / "score_submission.json").read_text())["metrics"]
        values = {k: {"store": float(store[k]), "submission": float(sub[k])} for k in PARITY_KEYS}
    except (OSError, ValueError, KeyError, TypeError):
        return None
    diff = max(abs(v["store"] - v["submission"]) for v in values.values())
    return {"values": values, "max_abs_diff": diff, "tolerance": PARITY_TOL,
            "ok": diff <= PARITY_TOL}


# ---- summaries --------------------------------------------------------------------------------

def stage_summary(rec: dict[str, Any], stage: str) -> dict[str, float] | None:
    """One stage of a chain: eval is the mean run time with the largest RSS."""
    runs = [m for k, m in rec["steps"].items() if k == stage or k.startswith(f"{stage}.")]
    if not runs:
        return None
    pick = statistics.fmean if stage == "eval" else max
    return {"wall_s": pick(m["wall_s"] for m in runs), "rss_mib": max(m["rss_mib"] for m in runs),
            "tree_rss_mib": max(m["tree_rss_mib"] for m in runs),
            "output_mib": sum(m["output_mib"] for m in runs)}


def val_chains(state: dict[str, Any]) -> list[dict[str, Any]]:
    return sorted((c for c in state["chains"].values() if c["split"] == "val"),
                  key=lambda c: c["scenes"])


def growth(state: dict[str, Any]) -> list[dict[str, Any]]:
    """Per stage and consecutive pair of val scales: time ratio / scenario ratio, RSS ratios."""
    chains = val_chains(state)
    rows = []
    for stage in VAL_STAGES:
        pairs = []
        for a, b in zip(chains, chains[1:], strict=False):
            sa, sb = stage_summary(a, stage), stage_summary(b, stage)
            if sa is None or sb is None:
                continue
            scen = b["scenes"] / a["scenes"]
            pairs.append({"from": a["scenes"], "to": b["scenes"], "scenario_ratio": scen,
                          "time_ratio": sb["wall_s"] / sa["wall_s"],
                          "time_vs_linear": sb["wall_s"] / sa["wall_s"] / scen,
                          "rss_ratio": sb["rss_mib"] / sa["rss_mib"],
                          "tree_rss_ratio": sb["tree_rss_mib"] / max(sa["tree_rss_mib"], 1e-9)})
        top = next((stage_summary(c, stage) for c in reversed(chains)
                    if stage_summary(c, stage) is not None), None)
        flags = []
        if pairs and pairs[-1]["to"] == chains[-1]["scenes"] \
                and pairs[-1]["time_vs_linear"] > TIME_TARGET:
            flags.append(f"time {pairs[-1]['time_vs_linear']:.2f}x linear > {TIME_TARGET}x")
        if top is not None and top["rss_mib"] >= RSS_TARGET_MIB:
            flags.append(f"peak RSS {top['rss_mib']:.0f} MiB >= 2 GiB")
        if top is not None and top["tree_rss_mib"] >= RSS_TARGET_MIB:
            flags.append(f"tree RSS {top['tree_rss_mib']:.0f} MiB >= 2 GiB")
        rows.append({"stage": stage, "pairs": pairs, "flags": flags})
    return rows


def verdict(state: dict[str, Any], rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The targets (memory, time growth) and the correctness checks, each met or not."""
    config, chains = state["config"], [c for c in val_chains(state) if c["done"]]
    out: dict[str, Any] = {"checks_ok": True, "lines": []}
    lines: list[str] = out["lines"]
    if chains:
        top = chains[-1]
        stages = [(s, stage_summary(top, s)) for s in VAL_STAGES]
        worst = max(((s, m) for s, m in stages if m), key=lambda x: x[1]["rss_mib"])
        worst_tree = max(((s, m) for s, m in stages if m), key=lambda x: x[1]["tree_rss_mib"])
        scale = f"N={top['scenes']}, {config['members']} members" + (
            "" if top["scenes"] == TARGET_SCENES and config["members"] == TARGET_MEMBERS
            else f" (the target names N={TARGET_SCENES} and {TARGET_MEMBERS} members)")
        met = worst[1]["rss_mib"] < RSS_TARGET_MIB
        out["memory_met"] = met
        lines.append(f"Every stage under 2 GiB peak RSS (largest process) at {scale}: "
                     f"{'met' if met else 'NOT met'} (largest: "
                     f"{STAGE_LABELS.get(worst[0], worst[0])} {worst[1]['rss_mib']:.0f} MiB).")
        tree = worst_tree[1]["tree_rss_mib"]
        out["tree_memory_met"] = tree < RSS_TARGET_MIB
        lines.append(f"Process-tree RSS (sampled) at the same scale: largest "
                     f"{STAGE_LABELS.get(worst_tree[0], worst_tree[0])} {tree:.0f} MiB "
                     f"({'under' if tree < RSS_TARGET_MIB else 'NOT under'} 2 GiB).")
        last = [(r["stage"], r["pairs"][-1]) for r in rows
                if r["pairs"] and r["pairs"][-1]["to"] == top["scenes"]]
        if last:
            stage, pair = max(last, key=lambda x: x[1]["time_vs_linear"])
            met = pair["time_vs_linear"] <= TIME_TARGET
            out["time_met"] = met
            lines.append(f"time(N={pair['to']}) / time(N={pair['from']}) within {TIME_TARGET}x of "
                         f"linear for every stage: {'met' if met else 'NOT met'} (worst: "
                         f"{STAGE_LABELS.get(stage, stage)} {pair['time_vs_linear']:.2f}x linear)."
                         + ("" if (pair["from"], pair["to"]) == (4000, TARGET_SCENES) else
                            f" The target names 4000 -> {TARGET_SCENES}."))
        else:
            lines.append("Time growth: not measured (one finished val scale).")
    else:
        lines.append("No val scale finished: no target can be judged.")
    for c in val_chains(state):
        p = c.get("parity")
        if p is not None:
            out["checks_ok"] &= bool(p["ok"])
            lines.append(f"Score parity N={c['scenes']} (store vs submission, |diff| <= "
                         f"{PARITY_TOL:g}): {'holds' if p['ok'] else 'FAILS'} "
                         f"(max |diff| {p['max_abs_diff']:.3g}).")
    for c in sorted(state["chains"].values(), key=lambda c: (c["scenes"], c["split"])):
        evals = [m for k, m in sorted(c["steps"].items()) if k.startswith("eval.")]
        if not evals:
            continue
        reused = all(m.get("cache_reused") for m in evals)
        out["checks_ok"] &= reused
        rewritten = sorted({Path(f).name for m in evals
                            for f in m.get("cache_files_rewritten_identical", [])})
        note = f"; {', '.join(rewritten)} rewritten with the same content" if rewritten else ""
        lines.append(f"Eval reuses the preprocessed cache ({c['split']} N={c['scenes']}, "
                     f"{len(evals)} runs: no shard written, rebuilt or removed{note}): "
                     f"{'yes' if reused else 'NO'}.")
        if c["split"] != "val":
            none = all(not m.get("metrics_json") and m.get("store") for m in evals)
            out["checks_ok"] &= none
            lines.append(f"Test split eval writes a store and no metrics.json (N={c['scenes']}):"
                         f" {'yes' if none else 'NO'}.")
    return out


# ---- the report -------------------------------------------------------------------------------

def _f(x: float | None, digits: int = 1) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def stage_rows(rec: dict[str, Any], members: int) -> list[str]:
    rows = []

    def row(label: str, m: dict[str, Any]) -> None:
        rows.append(f"| {label} | {_f(m['wall_s'], 2)} | {_f(m['rss_mib'])} | "
                    f"{_f(m['tree_rss_mib'])} | {_f(m['output_mib'], 2)} |")

    stages = VAL_STAGES if rec["split"] == "val" else TEST_STAGES
    for stage in stages:
        if stage != "eval":
            if stage in rec["steps"]:
                row(STAGE_LABELS.get(stage, stage), rec["steps"][stage])
            continue
        runs = [rec["steps"][f"eval.{m}"] for m in range(members) if f"eval.{m}" in rec["steps"]]
        for m in range(members):
            if f"eval.{m}" in rec["steps"]:
                row(f"eval member {m} (x{member_factor(m):g})", rec["steps"][f"eval.{m}"])
        if runs:
            keys = ("wall_s", "rss_mib", "tree_rss_mib", "output_mib")
            row(f"eval max of {len(runs)}", {k: max(r[k] for r in runs) for k in keys})
            row(f"eval mean of {len(runs)}", {k: statistics.fmean(r[k] for r in runs)
                                               for k in keys})
    return rows


TABLE_HEAD = ["| stage | wall s | peak RSS largest process MiB | peak RSS tree MiB | output MiB |",
              "|---|---:|---:|---:|---:|"]


def report(state: dict[str, Any], env: dict[str, Any], rev: str, dirty: bool | None,
           argv: list[str]) -> tuple[str, dict[str, Any]]:
    """The Markdown results and their machine-readable copy."""
    config = state["config"]
    rows = growth(state)
    judged = verdict(state, rows)
    revs = sorted({(m.get("revision"), m.get("dirty")) for c in state["chains"].values()
                   for m in c["steps"].values()}, key=str)
    flags = " ".join(env["cpu_flags_avx512_amx"]) or "none"
    parent_rss = max((m.get("parent_rss_mib", 0.0) for c in state["chains"].values()
                      for m in c["steps"].values()), default=0.0)
    dirty_text = {True: "DIRTY (tracked files differ from HEAD; written with --allow-dirty)",
                  False: "clean", None: "unknown (git could not tell)"}[dirty]
    lines = [
        f"# Leaderboard-scale CLI chain at {rev}", "",
        f"- revision: `{rev}`, tree {dirty_text}",
        "- stages measured at: " + ", ".join(
            f"`{r}`{' (dirty)' if d else ''}" for r, d in revs),
        f"- date: {now()} (state started {state['created']})",
        f"- command: `{shlex.join(argv)}`",
        f"- CPU: {env['cpu_model']}; {env['cpu_count']} cores ({env['cpu_affinity']} usable); "
        f"torch CPU capability {env['torch_capability']}; avx512/amx flags: {flags}",
        f"- RAM: {_f(env['ram_gib'])} GiB; python {env['python']}, torch {env['torch']} "
        f"({env['torch_threads']} threads), pyarrow {env['pyarrow']}, av2 {env['av2']}",
        f"- members: {config['members']}; predictor `{PREDICTOR}` with `--set speed_factors=` "
        f"{DEFAULT_SPEED_FACTORS} x (" + ", ".join(
            f"{member_factor(m):g}" for m in range(config["members"])) + "); other eval options"
        " default (`--tracks scored`, `--store-coordinates float32`, `--batch-size 16`, "
        "`--device auto`)",
        f"- synth / preprocess: `--workers {config['workers']}`, synth `--seed {config['seed']}`;"
        " every stage `--no-progress`; data read with `--dataset av2`",
        f"- measures: wall s from spawn to exit; peak RSS largest process = ru_maxrss of "
        "os.wait4 (the largest single process among the CLI process and its waited-for "
        "descendants; at least this script's RSS at the spawn, "
        f"{parent_rss:.0f} MiB); peak RSS tree = largest summed VmRSS of the process tree, "
        f"sampled every {config['sample_interval']} s; output = disk space (blocks, as du) of "
        "what the stage wrote",
    ]
    base = state.get("baseline")
    if base:
        pyc = " (PYTHONDONTWRITEBYTECODE is set: modules are compiled at every start)" \
            if env.get("pythondontwritebytecode") else ""
        lines.append(f"- start-up baseline (`python -m trajbench list`): {base['wall_s']:.2f} s, "
                     f"{base['rss_mib']:.0f} MiB, part of every stage's figures{pyc}")
    for rec in val_chains(state):
        lines += ["", f"## val, N={rec['scenes']}" + ("" if rec["done"] else " (unfinished)"),
                  "", *TABLE_HEAD, *stage_rows(rec, config["members"])]
        if "disk_free_gib_at_start" in rec:
            lines += ["", f"Disk free at the start: {rec['disk_free_gib_at_start']:.1f} GiB."]
    chains = val_chains(state)
    if len(chains) > 1:
        pairs = [(a["scenes"], b["scenes"]) for a, b in zip(chains, chains[1:], strict=False)]
        head = "| stage | " + " | ".join(f"{a}->{b} time/linear | {a}->{b} RSS ratio"
                                         for a, b in pairs) + " | flag |"
        lines += ["", "## Growth (val; eval: mean run time, largest RSS)", "",
                  "time/linear = (time ratio) / (scenario ratio), 1.0 = linear; RSS ratio of "
                  "the largest process. Flags: time at the largest scale > "
                  f"{TIME_TARGET}x linear, peak RSS at the largest scale >= 2 GiB.", "",
                  head, "|---|" + "---:|---:|" * len(pairs) + "---|"]
        for r in rows:
            got = {(p["from"], p["to"]): p for p in r["pairs"]}
            cells = []
            for pair in pairs:
                p = got.get(pair)
                cells += [_f(p["time_vs_linear"], 2), _f(p["rss_ratio"], 2)] if p else ["-", "-"]
            lines.append(f"| {STAGE_LABELS.get(r['stage'], r['stage'])} | " + " | ".join(cells)
                         + f" | {'; '.join(r['flags']) or '-'} |")
    for rec in sorted((c for c in state["chains"].values() if c["split"] != "val"),
                      key=lambda c: c["scenes"]):
        lines += ["", f"## Test-shaped split (history only), N={rec['scenes']}"
                  + ("" if rec["done"] else " (unfinished)"), "",
                  *TABLE_HEAD, *stage_rows(rec, config["members"])]
        evals = [m for k, m in sorted(rec["steps"].items()) if k.startswith("eval.")]
        if evals:
            wrote = [k for k, m in sorted(rec["steps"].items())
                     if k.startswith("eval.") and m.get("metrics_json")]
            said = evals[0].get("no_metrics_line") or "(no 'no metrics' line)"
            metrics = f"metrics.json for {', '.join(wrote)}" if wrote else "no metrics.json"
            lines += ["", f"Eval wrote a store and {metrics} in each of {len(evals)} runs; "
                      f"it printed: `{said[:200]}`"]
    lines += ["", "## Score parity (score of the ensemble store vs score --submission)", ""]
    for rec in chains:
        p = rec.get("parity")
        if p is None:
            lines.append(f"- N={rec['scenes']}: not measured")
            continue
        vals = "; ".join(f"{k} {v['store']:.12g} vs {v['submission']:.12g}"
                         for k, v in p["values"].items())
        lines.append(f"- N={rec['scenes']}: {vals}; max |diff| {p['max_abs_diff']:.3g} "
                     f"({'<=' if p['ok'] else '>'} {PARITY_TOL:g})")
    lines += ["", "## Verdict", "", *(f"- {x}" for x in judged["lines"])]
    payload = {"revision": rev, "dirty": dirty, "date": now(), "argv": argv,
               "environment": env, "state": state, "growth": rows, "verdict": judged}
    return "\n".join(lines) + "\n", payload


# ---- main -------------------------------------------------------------------------------------

def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--workdir", type=Path, required=True,
                   help="data, caches, stores, logs and state.json (resumable)")
    p.add_argument("--scenes", type=int, nargs="+", default=[1000, 4000, 24984],
                   help="val split sizes (default 1000 4000 24984)")
    p.add_argument("--test-scenes", type=int, default=None,
                   help="test-shaped split size (default: the smallest --scenes; 0: none)")
    p.add_argument("--members", type=int, default=5, help="ensemble members (1-10; default 5)")
    p.add_argument("--workers", type=int, default=2, help="synth / preprocess workers (2)")
    p.add_argument("--seed", type=int, default=0, help="synth seed (0)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results/leaderboard_scale.md"),
                   help="Markdown results")
    p.add_argument("--json", type=Path, default=None, help="also write the results as JSON")
    p.add_argument("--keep", action="store_true",
                   help="keep each scale's data, cache and stores (default: delete when done)")
    p.add_argument("--stages", nargs="+", choices=VAL_STAGES, default=list(VAL_STAGES),
                   help="run only these stages (debugging)")
    p.add_argument("--allow-dirty", action="store_true",
                   help="write results from a tree with uncommitted changes (marked)")
    p.add_argument("--sample-interval", type=float, default=0.1,
                   help="seconds between process-tree RSS samples (0.1; a sample scans /proc)")
    args = p.parse_args(argv)
    if any(n < 1 for n in args.scenes) or not 1 <= args.members <= 10 or args.workers < 1:
        p.error("--scenes must be >= 1, --members 1-10, --workers >= 1")
    if not 0.05 <= args.sample_interval <= 1.0:
        p.error("--sample-interval must be within 0.05-1 s")
    args.scenes = sorted(set(args.scenes))
    if args.test_scenes is None:
        args.test_scenes = args.scenes[0]
    if args.test_scenes < 0:
        p.error("--test-scenes must be >= 0")
    args.workdir = args.workdir.resolve()
    return args


def chains(args: argparse.Namespace) -> Iterator[Chain]:
    """val chains by size, the test chain after the val chain of the same or smaller size."""
    todo = [(n, 0, Chain("val", n, args.workdir / str(n))) for n in args.scenes]
    if args.test_scenes:
        n = args.test_scenes
        todo.append((n, 1, Chain("test", n, args.workdir / f"test-{n}")))
    for _, _, chain in sorted(todo, key=lambda x: (x[0], x[1])):
        yield chain


def _terminate(signum: int, _frame: object) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    full_argv = ["python", "benchmarks/leaderboard_scale.py",
                 *(sys.argv[1:] if argv is None else argv)]
    rev, dirty = revision([args.out] + ([args.json] if args.json else []))
    if dirty is not False and not args.allow_dirty:
        refuse(f"the tree at {rev} is {'dirty' if dirty else 'of unknown state'}: commit, or "
               "pass --allow-dirty (the results are then marked)")
    signal.signal(signal.SIGTERM, _terminate)
    args.workdir.mkdir(parents=True, exist_ok=True)
    config = {"members": args.members, "workers": args.workers, "seed": args.seed,
              "predictor": PREDICTOR, "sample_interval": args.sample_interval,
              "speed_factors": [member_speed_factors(m) for m in range(args.members)]}
    state = State(args.workdir / "state.json", config)
    state.data["invocations"].append({"date": now(), "argv": full_argv, "revision": rev,
                                      "dirty": dirty})
    state.save()
    progress(f"leaderboard_scale at {rev}{' (dirty)' if dirty else ''}: workdir {args.workdir}, "
             f"scenes {args.scenes}, test {args.test_scenes or 'none'}, members {args.members}")
    runner = Runner(args, state, rev, dirty)
    try:
        runner.baseline()
        for chain in chains(args):
            runner.run_chain(chain)
            write_results(args, state, rev, dirty, full_argv, quiet=True)
    except StageFailed as exc:
        progress(f"stopped: {exc} failed; {state.path} keeps the finished stages")
        return 1
    except KeyboardInterrupt:
        progress(f"interrupted; {state.path} keeps the finished stages")
        return 130
    judged = write_results(args, state, rev, dirty, full_argv, quiet=False)
    for line in judged["lines"]:
        progress(line)
    return 0 if judged["checks_ok"] else 3


_ENV: dict[str, Any] = {}


def write_results(args: argparse.Namespace, state: State, rev: str, dirty: bool | None,
                  argv: list[str], quiet: bool) -> dict[str, Any]:
    if not _ENV:
        _ENV.update(environment())
    text, payload = report(state.data, _ENV, rev, dirty, argv)
    write_atomic(args.out, text)
    if args.json is not None:
        write_atomic(args.json, json.dumps(payload, indent=1) + "\n")
    if not quiet:
        progress(f"results: {args.out}" + (f" and {args.json}" if args.json else ""))
    return dict(payload["verdict"])


if __name__ == "__main__":
    sys.exit(main())
