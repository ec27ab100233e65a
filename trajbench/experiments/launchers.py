"""Launchers: who runs a table's pending jobs.

* `LocalLauncher` (default): one job after another in this process, through the engine's typed
  requests (`trajbench.engine.train` / `evaluate`), exactly what ``trajbench train`` / ``eval``
  would do.
* `SubmititLauncher`: each pending job becomes one `submitit` job (SLURM on a cluster; the
  ``local`` executor runs them as subprocesses of this machine, for tests and small boxes).
  With ``wait`` it waits for them; otherwise it returns once they are submitted and a later
  ``reproduce --aggregate`` builds the table from whatever has finished.
* ``--plan`` (the CLI's ``--launcher plan``) runs nothing: it prints each pending request as a
  ``trajbench`` command line for any other scheduler.

One process at a time runs a job: `run_job` holds the job's run folder (``RUN_DIR/.lock``,
`trajbench.locks.hold`) for the whole job and checks what is pending only once it holds it, so
two ``reproduce --workdir W`` running at the same time never train (or evaluate) a job twice.
`LocalLauncher` first runs every job that no other process holds, then comes back to the held
ones and waits for their holders (a line names each; no time limit unless ``wait_timeout``),
by which time they are usually done and skipped; a holder that dies releases its lock, and the
job is taken over (training resumes from its ``last.pt``). A submitit job waits the same way.

A job that raises never stops the table: its traceback is appended to ``RUN_DIR/error.log``
and returned in the `JobOutcome`, whose error ends up in the table's status column (and in full
in the JSON).
"""

from __future__ import annotations

import datetime as _dt
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from trajbench.engine.requests import EvalRequest, TrainRequest
from trajbench.experiments.jobs import Job
from trajbench.locks import LockedError, hold


@dataclass(frozen=True)
class JobOutcome:
    """What became of one job: ``state`` is ``done``, ``failed`` or ``submitted``.

    ``error``: the traceback of a failed job; ``detail``: a short line (the exception, or the
    scheduler's job id)."""

    state: str
    detail: str = ""
    error: str | None = None

    @property
    def failed(self) -> bool:
        return self.state == "failed"

    def status(self, job: Job) -> str:
        """The table's status text for this outcome."""
        if self.state == "failed":
            return f"failed: {self.detail} (traceback: {job.error_log})"
        if self.state == "submitted":
            return f"pending (submitted: {self.detail})"
        return "done"


def run_request(request: TrainRequest | EvalRequest) -> None:
    """Run one request through the engine."""
    from trajbench.engine import evaluate, train

    if isinstance(request, TrainRequest):
        train(request)
    else:
        evaluate(request)


def run_job(job: Job, wait: bool = True, timeout: float | None = None) -> JobOutcome:
    """Train (if needed) and evaluate one job in this process, holding its run folder (module
    docstring); a failure is caught, its traceback kept in ``job.error_log`` and in the outcome.

    When another process holds the job: with `wait`, wait for it (at most `timeout` seconds,
    else a failed outcome saying so), then run what is still pending (usually nothing);
    without, raise `LockedError`."""
    try:
        with hold(job.run_dir, f"job {job.id}", wait=wait, timeout=timeout):
            return _run_pending(job)  # catches every failure of the job itself
    except LockedError as exc:  # raised by hold only
        if not wait:
            raise
        _append_error(job.error_log, job.training or job.evaluation, str(exc))
        return JobOutcome("failed", str(exc), str(exc))


def _run_pending(job: Job) -> JobOutcome:
    for request in job.pending():
        try:
            run_request(request)
        except Exception as exc:  # one failed job never stops the table
            text = traceback.format_exc()
            _append_error(job.error_log, request, text)
            print(text, flush=True)
            return JobOutcome("failed", f"{type(exc).__name__}: {exc}", text)
    return JobOutcome("done")


def _append_error(path: Path, request: TrainRequest | EvalRequest, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    stamp = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    with open(path, "a") as f:
        f.write(f"--- {stamp} {type(request).__name__}\n{request!r}\n{text}\n")


class Launcher(Protocol):
    """Runs (or submits) pending jobs; returns an outcome per job's run folder."""

    def launch(self, jobs: Sequence[Job]) -> dict[Path, JobOutcome]: ...


class LocalLauncher:
    """Every pending job in this process, one after another; the jobs another process holds
    last, waiting for it (at most `wait_timeout` seconds each; None: no limit)."""

    def __init__(self, wait_timeout: float | None = None) -> None:
        self.wait_timeout = wait_timeout

    def launch(self, jobs: Sequence[Job]) -> dict[Path, JobOutcome]:
        outcomes: dict[Path, JobOutcome] = {}
        held: list[Job] = []
        for i, job in enumerate(jobs, 1):
            print(f"[{i}/{len(jobs)}] {job.predictor} seed {job.seed} -> {job.run_dir}",
                  flush=True)
            if not job.pending():
                outcomes[job.run_dir] = JobOutcome("done")
                continue
            try:
                outcomes[job.run_dir] = run_job(job, wait=False)
            except LockedError as exc:
                print(f"  {exc}; coming back to it after the other jobs", flush=True)
                held.append(job)
        for job in held:
            print(f"{job.predictor} seed {job.seed} -> {job.run_dir} (held by another process)",
                  flush=True)
            outcomes[job.run_dir] = run_job(job, wait=True, timeout=self.wait_timeout)
        return {job.run_dir: outcomes[job.run_dir] for job in jobs if job.run_dir in outcomes}


#: ``--launcher-option`` names that are SLURM's own (given to submitit with a ``slurm_`` prefix)
SLURM_OPTIONS = ("partition", "account", "qos", "constraint", "exclude", "additional_parameters",
                 "array_parallelism", "gres")


class SubmititLauncher:
    """Each pending job as a `submitit` job (see the module docstring).

    Args:
        folder: submitit's log folder (one sub-folder per job: stdout, stderr, pickles).
        cluster: ``None`` (SLURM when ``sbatch`` exists, else local), ``"slurm"``, ``"local"``
            (subprocesses of this process, so it must wait) or ``"debug"`` (in this process,
            when the result is asked for).
        options: executor parameters: submitit's generic ones (``timeout_min``,
            ``gpus_per_node``, ``cpus_per_task``, ``mem_gb``, ``nodes``, ``tasks_per_node``,
            ``name``) and SLURM's (`SLURM_OPTIONS`, e.g. ``partition``).
        wait: wait for every job and report its outcome; otherwise return once submitted.
    """

    def __init__(self, folder: Path, cluster: str | None = None,
                 options: dict[str, Any] | None = None, wait: bool = True) -> None:
        self.folder, self.cluster, self.wait = Path(folder), cluster, wait
        self.options = dict(options or {})

    def executor(self) -> Any:
        try:
            import submitit
        except ImportError:
            raise ValueError("--launcher submitit needs the submitit package "
                             "(pip install submitit)") from None
        executor = submitit.AutoExecutor(folder=self.folder, cluster=self.cluster)
        params = {(f"slurm_{k}" if k in SLURM_OPTIONS else k): v for k, v in self.options.items()}
        params.setdefault("name", "trajbench")
        executor.update_parameters(**params)
        return executor

    def launch(self, jobs: Sequence[Job]) -> dict[Path, JobOutcome]:
        pending = [job for job in jobs if job.pending()]
        outcomes = {job.run_dir: JobOutcome("done") for job in jobs if not job.pending()}
        if not pending:
            return outcomes
        executor = self.executor()
        if not self.wait and executor.cluster == "local":
            raise ValueError("--no-wait needs a cluster scheduler: submitit's local executor "
                             "stops its jobs when this process exits; drop --no-wait")
        submitted = [(job, executor.submit(run_job, job)) for job in pending]
        for job, handle in submitted:
            print(f"submitted {job.predictor} seed {job.seed} as job {handle.job_id} "
                  f"-> {job.run_dir}", flush=True)
        for job, handle in submitted:
            if not self.wait:
                outcomes[job.run_dir] = JobOutcome("submitted", f"job {handle.job_id}")
                continue
            try:
                outcomes[job.run_dir] = handle.result()
            except Exception as exc:  # the job died outside run_job (killed, timed out, ...)
                text = f"{type(exc).__name__}: {exc}"
                _append_error(job.error_log, job.evaluation, text)
                outcomes[job.run_dir] = JobOutcome("failed", text.splitlines()[0], text)
        return outcomes


def make_launcher(name: str, workdir: Path, options: dict[str, Any] | None = None,
                  wait: bool = True) -> Launcher:
    """``local`` or ``submitit`` (``plan`` is the CLI's: it prints instead of launching).

    For submitit, ``options`` may hold ``cluster`` (slurm, local, debug) besides the executor
    parameters."""
    if name == "local":
        if options:
            raise ValueError("--launcher-option applies to --launcher submitit only")
        return LocalLauncher()
    if name == "submitit":
        options = dict(options or {})
        cluster = options.pop("cluster", None)
        return SubmititLauncher(Path(workdir) / "submitit", cluster, options, wait)
    raise ValueError(f"--launcher {name!r}: use local, plan or submitit")
