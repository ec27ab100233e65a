"""The training loop: the reference recipe (section 4.2), resumable, single process or DDP.

One call of `train_run` runs (or resumes, or skips) the run described by a `RunSpec` in ``RUN_DIR``
(layout and checkpoint format: `trajbench.engine.runs`). Per epoch ``e``:

1. LR = polyline(e) on every Adam param group; torch / numpy / random reseeded from
   ``(seed, rank, epoch)`` (dropout differs per rank; resume is exact without replaying RNG);
2. this rank's slice of the ``(seed, epoch)``-shuffled global batches (`engine.data`), mirror
   draws per ``(seed, epoch, scene index)``; one optimizer step per batch, losses logged per step
   (mean over ranks); the forward pass runs in the spec's precision
   (`trajbench.precision.autocast`: nothing for fp32, bf16 autocast otherwise), the loss and
   backward outside it on fp32 outputs; weights and Adam's state are fp32 either way;
3. validation when the schedule says so (always on the final epoch); best = lowest
   ``brier_min_fde_k6`` among eligible epochs; an epoch whose ``brier_min_fde_k6`` is not finite
   (inf / NaN) is never best (best stays the previous finite epoch, or none), which is said in a
   printed line and listed in ``metrics.json`` under ``non_finite_epochs``;
4. rank 0 writes ``best.pt`` (when improved), then ``last.pt``, then the milestone copy, each
   atomically; a kill at any moment resumes from the last complete epoch, and the log is cut
   back to that epoch.

Resume: from ``last.pt``; when it does not load (damaged, another run's), from the newest
checkpoint of the run that does (`trajbench.engine.runs.find_resume_checkpoint`), said in a
printed line, a log record and the ``resumed_from`` entry of the next epoch line of the log.

Only one process trains a run folder at a time: rank 0 holds ``RUN_DIR/.lock``
(`trajbench.locks.hold`) for the whole `train_run`; a second ``trajbench train`` of the same
folder fails in one line naming the holder's pid (`LockedError`, exit 2), on every rank.

Every JSON file written here (``log.jsonl``, ``val_*.json``, ``metrics.json``) is strict JSON
(`trajbench.evaluation.results.dumps_strict`): a non-finite float is ``null`` and the document's
``non_finite_values`` key says where (`restore_non_finite` puts it back).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import random
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, cast

import numpy as np
import torch
from tqdm.auto import tqdm

from trajbench.config_fields import first_line
from trajbench.data.batch import SceneDataset
from trajbench.engine import data as D
from trajbench.engine import distributed as dist
from trajbench.engine.runs import (
    CHECKPOINT_FORMAT,
    RunSpec,
    build_predictor,
    check_run_dir,
    clear_run_dir,
    copy_durable,
    find_resume_checkpoint,
    is_done,
    load_checkpoint,
    read_config,
    run_hash,
    save_checkpoint,
    write_config,
)
from trajbench.engine.schedule import PolylineLR, ValSchedule, milestone_epochs
from trajbench.engine.validate import BEST_METRIC, ValResult, validate
from trajbench.evaluation.results import dumps_strict, restore_non_finite
from trajbench.features.augment import MirrorMode
from trajbench.features.config import FeatureConfig
from trajbench.forecast import Predictor
from trajbench.io import atomic_write_text, remove_stale_temp_files
from trajbench.locks import LockedError, hold
from trajbench.precision import autocast, machine_description, upcast
from trajbench.precision import resolve as resolve_precision
from trajbench.registry import build_adapter
from trajbench.revision import git_revision

logger = logging.getLogger(__name__)

@dataclass
class TrainResult:
    """What `train_run` did: ``skipped`` is True when the run was already finished; ``model`` is
    the trained predictor after the last epoch (None when skipped); ``is_main``: this process is
    rank 0 (the others have empty ``metrics``)."""

    run_dir: Path
    run_id: str
    metrics: dict[str, Any]
    skipped: bool
    seconds: float
    model: Predictor | None = None
    is_main: bool = True


class RunLog:
    """Append-only JSONL log (rank 0), flushed per line, strict JSON (`dumps_strict`);
    `truncate` drops epochs >= n."""

    def __init__(self, path: Path, enabled: bool) -> None:
        self.path, self.enabled = path, enabled
        self._file: IO[str] | None = None

    def truncate(self, epochs_done: int) -> None:
        if not self.enabled or not self.path.is_file():
            return
        kept = []
        for line in self.path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:  # a line torn by a kill
                continue
            if record.get("epoch", 0) < epochs_done:
                kept.append(line)
        atomic_write_text(self.path, "".join(f"{line}\n" for line in kept))

    def write(self, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        if self._file is None:
            self._file = open(self.path, "a")  # noqa: SIM115 - kept open for the whole run
        self._file.write(dumps_strict(record) + "\n")
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def _tensorboard(run_dir: Path, enabled: bool, purge_step: int):
    if not enabled:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # optional
        return None
    return SummaryWriter(str(run_dir / "tb"), purge_step=purge_step or None)


def seed_everything(seed: int) -> None:
    seed = int(seed) % (2**32)
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)  # also seeds every CUDA device


def _rng_record() -> dict[str, Any]:
    # legacy=True (the default) gives the tuple form for the global MT19937 state; numpy's stub
    # types the no-argument call as the dict form
    np_state = np.random.get_state(legacy=True)
    if not isinstance(np_state, tuple):
        raise TypeError(f"numpy's global RNG is not MT19937 ({np_state['bit_generator']})")
    return {"torch": torch.get_rng_state(),
            "numpy": [np_state[0], np_state[1].tolist(), *map(float, np_state[2:])],
            "python": [random.getstate()[0], list(random.getstate()[1])]}


def _prepare_data(spec: RunSpec, cache_root: Path, info: dist.DistInfo,
                  progress: bool) -> dict[str, Path]:
    """Rank 0 preprocesses train and val (resumable); the others wait and get the paths."""
    dirs = None
    if info.is_main:
        adapter = build_adapter(spec.dataset, spec.options)
        config = FeatureConfig.for_dataset(spec.layout)
        if config.to_dict() != spec.feature_config:
            raise ValueError("the feature config of this trajbench version differs from the "
                             "run's (config.json); start a new run")
        dirs = {split: str(D.prepare_split(adapter, spec.dataset, spec.root, split, cache_root,
                                           config=config, limit=limit,
                                           progress=progress).cache_dir)
                for split, limit in (("train", spec.limit_train), ("val", spec.limit_val))}
    dirs = dist.broadcast_object(info, dirs)
    return {k: Path(v) for k, v in dirs.items()}


def _resume(run_dir: Path, run_id: str, info: dist.DistInfo
            ) -> tuple[dict[str, Any], dict[str, Any]] | None:
    """The checkpoint to resume from as ``(record, state)``, or None to start at epoch 0.

    Rank 0 picks it (`find_resume_checkpoint`: ``last.pt``, else the newest checkpoint of the
    run that loads), says which one (a printed line and a ``trajbench.engine.loop`` log record,
    and the same for every checkpoint that did not load, with the reason) and tells the other
    ranks, which load the same file.
    ``record`` goes into the first epoch line of ``log.jsonl`` as ``resumed_from``.
    """
    record: dict[str, Any] | None = None
    state: dict[str, Any] | None = None
    if info.is_main:
        point = find_resume_checkpoint(run_dir, run_id)
        for path, reason in point.rejected:
            _say(logging.WARNING, f"checkpoint {path} not used: {reason}")
        if point.restored_best is not None:
            _say(logging.WARNING, f"restored {run_dir / 'best.pt'} from {point.restored_best} "
                                  "(a checkpoint of the same epoch)")
        state = point.state
        if state is not None and point.path is not None:
            record = {"checkpoint": point.path.name, "epoch": int(state["epoch"]),
                      "fallback": point.fallback,
                      "rejected": [{"file": p.name, "reason": r} for p, r in point.rejected]}
            how = "falling back to" if point.fallback else "resuming from"
            _say(logging.WARNING if point.fallback else logging.INFO,
                 f"run {run_id}: {how} {point.path} ({state['epoch']} epochs done)")
        elif point.rejected:
            _say(logging.WARNING, f"run {run_id}: no checkpoint of this run loads; starting "
                                  "from epoch 0")
    record = dist.broadcast_object(info, record)
    if record is None:
        return None
    if state is None:  # another rank: the file rank 0 chose
        state = load_checkpoint(run_dir / record["checkpoint"], run_id)
    return record, state


def _say(level: int, message: str) -> None:
    """`message` as a printed line and as a log record of this module's logger. Without any
    logging handler (the CLI sets none up) the record is not emitted: Python's last-resort
    handler would only print the line a second time, on stderr."""
    print(message, flush=True)
    if logger.hasHandlers():
        logger.log(level, message)


def non_finite_epochs(history: list[dict[str, Any]]) -> list[int]:
    """The validated epochs of `history` whose `BEST_METRIC` is not finite (never best)."""
    return [int(h["epoch"]) for h in history
            if h.get("val") and not _finite(h["val"].get(BEST_METRIC))]


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and math.isfinite(value)


def _finish(run_dir: Path, spec: RunSpec, state: TrainState, seconds: float) -> dict:
    """Write ``metrics.json`` (strict JSON) and ``DONE``; ``best_epoch`` / ``best`` are None
    when no eligible epoch had a finite `BEST_METRIC`."""
    history = state.history
    final = next((h for h in reversed(history) if h.get("val")), None)
    best = state.best
    has_best = int(best["epoch"]) >= 0
    metrics = {
        "run_id": run_hash(spec), "predictor": spec.predictor, "dataset": spec.dataset,
        "seed": spec.seed, "epochs": spec.epochs, "precision": spec.precision,
        "best_metric": BEST_METRIC,
        "best_epoch": best["epoch"] if has_best else None,
        "best": best["metrics"] if has_best else None,
        "non_finite_epochs": non_finite_epochs(history),
        "final_epoch": final["epoch"] if final else None, "final": final["val"] if final else None,
        "train_loss_final": history[-1]["train_loss"] if history else None,
        "history": [{k: v for k, v in h.items() if k not in ("seconds", "hardware")}
                    for h in history],
        "seconds": seconds,
        #: the machines that trained it (one unless a resume moved it), from the epoch logs
        "hardware": list(dict.fromkeys(h["hardware"] for h in history if h.get("hardware"))),
    }
    atomic_write_text(run_dir / "metrics.json", dumps_strict(metrics, indent=2))
    atomic_write_text(run_dir / "DONE", run_hash(spec) + "\n")
    return metrics


@dataclass
class TrainState:
    """What a run carries from epoch to epoch (and into its checkpoints)."""

    epoch: int = 0
    global_step: int = 0
    best: dict[str, Any] = field(
        default_factory=lambda: {"epoch": -1, "value": math.inf, "metrics": None})
    history: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {"epoch": self.epoch, "global_step": self.global_step, "best": self.best,
                "history": self.history}

    @classmethod
    def from_checkpoint(cls, ckpt: dict[str, Any]) -> TrainState:
        return cls(int(ckpt["epoch"]), int(ckpt["global_step"]), ckpt["best"],
                   list(ckpt["history"]))


@dataclass
class TrainContext:
    """What every epoch of one run uses: the spec, the process, the model and its data."""

    spec: RunSpec
    run_id: str
    run_dir: Path
    info: dist.DistInfo
    model: Predictor
    ddp_model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    lr_at: PolylineLR
    train_set: SceneDataset
    train_batches: D.EpochBatches
    train_loader: Any
    val_loader: Any
    schedule: ValSchedule
    with_rpe: bool
    num_workers: int
    log: RunLog
    board: Any
    show: bool
    milestones: set[int]
    #: where the run resumed (`_resume`), written into the next epoch line of the log once
    resumed_from: dict[str, Any] | None = None
    #: of the forward passes (the spec's: ``fp32`` or ``bf16``)
    precision: str = "fp32"


def train_run(spec: RunSpec, run_dir: str | Path, *, workdir: str | Path | None = None,
              cache_root: str | Path | None = None, device: str = "auto",
              threads: int | None = None, progress: bool = True, keep_milestones: bool = True,
              force: bool = False, num_workers: int | None = None,
              info: dist.DistInfo | None = None) -> TrainResult:
    """Train (or resume, or skip when finished) the run `spec` in `run_dir`.

    Args:
        workdir: shared folder of runs (default: ``run_dir``'s parent); caches go to
            ``workdir/cache`` unless `cache_root` is given.
        device: ``auto`` (CUDA if available), ``cpu``, ``cuda``, ...
        threads: torch intra-op threads (None: torch's default).
        keep_milestones: keep ``epoch_XXX.pt`` copies at 20/40/60/80 % of the epochs.
        force: discard a run folder that belongs to another spec instead of refusing.
        info: an already initialised process group (default: from the torchrun environment).

    Raises `LockedError` (on every rank) when another process holds `run_dir` (module
    docstring).
    """
    t0 = time.perf_counter()
    run_dir = Path(run_dir).resolve()
    own_group = info is None
    info = info or dist.init_distributed(device)
    try:
        if spec.world_size != info.world_size:  # the same run id (`runs.hashed_fields`)
            spec = dataclasses.replace(spec, world_size=info.world_size)
        if threads:
            torch.set_num_threads(int(threads))
        if num_workers is None:
            num_workers = D.default_workers(info.device)
        with _hold_run_dir(run_dir, info):
            result = _train(spec, run_dir, Path(workdir) if workdir else run_dir.parent,
                            Path(cache_root) if cache_root else None, threads, progress,
                            keep_milestones, force, num_workers, info, t0)
        result.is_main = info.is_main
        return result
    finally:
        if own_group:
            dist.shutdown(info)


@contextmanager
def _hold_run_dir(run_dir: Path, info: dist.DistInfo) -> Iterator[None]:
    """Rank 0 holds `run_dir` (`trajbench.locks.hold`) for the block; when another process
    holds it, every rank raises the same `LockedError` (the others never take the lock, so
    they cannot deadlock on it)."""
    with ExitStack() as stack:
        refusal: str | None = None
        if info.is_main:
            try:
                stack.enter_context(hold(run_dir, "training"))
            except LockedError as exc:
                refusal = str(exc)
        refusal = dist.broadcast_object(info, refusal)
        if refusal is not None:
            raise LockedError(refusal)
        yield


def _claim_run_dir(spec: RunSpec, run_dir: Path, force: bool, info: dist.DistInfo) -> None:
    """Refuse (or with `force` clear) a run folder that holds another run."""
    existing = read_config(run_dir)
    if existing is not None and existing.get("run_id") != run_hash(spec):
        if not force:
            check_run_dir(run_dir, spec)  # raises, on every rank
        if info.is_main:
            clear_run_dir(run_dir)
        dist.barrier(info)


def _train(spec: RunSpec, run_dir: Path, workdir: Path, cache_root: Path | None,
           threads: int | None, progress: bool, keep_milestones: bool, force: bool,
           num_workers: int, info: dist.DistInfo, t0: float) -> TrainResult:
    run_id = run_hash(spec)
    _claim_run_dir(spec, run_dir, force, info)
    if is_done(run_dir):
        metrics = restore_non_finite(json.loads((run_dir / "metrics.json").read_text()))
        return TrainResult(run_dir, run_id, metrics, True, time.perf_counter() - t0)
    cache_root = cache_root or workdir / "cache"
    main = info.is_main
    if main:
        run_dir.mkdir(parents=True, exist_ok=True)
        remove_stale_temp_files(run_dir)  # half-written checkpoints of a killed run
        write_config(run_dir, spec, {"workdir": str(workdir), "cache_root": str(cache_root),
                                     "device": str(info.device), "threads": threads,
                                     "num_workers": num_workers,
                                     "deterministic": torch.are_deterministic_algorithms_enabled(),
                                     "git_revision": git_revision()})
    caches = _prepare_data(spec, cache_root, info, progress and main)

    # model, optimizer, resume
    seed_everything(spec.seed)
    model = build_predictor(spec.predictor, spec.predictor_config).to(info.device)
    lr_at = PolylineLR(tuple(spec.lr["milestones"]), tuple(spec.lr["values"]))
    opt = spec.optimizer
    optimizer = torch.optim.Adam(model.parameters(), lr=lr_at(0), betas=tuple(opt["betas"]),
                                 weight_decay=opt["weight_decay"])
    state = TrainState()
    resumed = _resume(run_dir, run_id, info)
    if resumed is not None:
        ckpt = resumed[1]
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        state = TrainState.from_checkpoint(ckpt)
    log = RunLog(run_dir / "log.jsonl", main)
    log.truncate(state.epoch)
    if state.epoch >= spec.epochs:  # killed after the last checkpoint, before DONE
        metrics = _finish(run_dir, spec, state, time.perf_counter() - t0) if main else {}
        dist.barrier(info)
        return TrainResult(run_dir, run_id, metrics, False, time.perf_counter() - t0, model)

    with_rpe = "rpe" in getattr(model, "consumes", ("rpe",))
    # make_spec accepts only these modes (and `mirror` refuses others)
    mirror_mode = cast("MirrorMode | None", spec.mirror)
    train_set = SceneDataset(caches["train"], mirror_mode=mirror_mode,
                             mirror_prob=spec.mirror_prob, seed=spec.seed)
    val_set = SceneDataset(caches["val"])
    per_rank = spec.batch_size // info.world_size
    train_batches = D.EpochBatches(len(train_set), spec.batch_size, spec.seed,
                                   info.world_size, info.rank)
    ctx = TrainContext(
        spec=spec, run_id=run_id, run_dir=run_dir, info=info, model=model,
        ddp_model=dist.wrap_model(model, info), optimizer=optimizer, lr_at=lr_at,
        train_set=train_set, train_batches=train_batches,
        train_loader=D.loader(train_set, train_batches, with_rpe, num_workers, info.device),
        val_loader=D.loader(val_set, D.val_batches(len(val_set), per_rank, info.world_size,
                                                   info.rank), with_rpe, num_workers,
                            info.device),
        schedule=ValSchedule(**dict(spec.val_schedule.items())), with_rpe=with_rpe,
        num_workers=num_workers, log=log, board=_tensorboard(run_dir, main, state.global_step),
        show=progress and main,
        milestones=milestone_epochs(spec.epochs) if keep_milestones else set(),
        resumed_from=resumed[0] if resumed is not None else None,
        # concrete already; rank 0 warns when the spec says bf16 and this device lacks it
        precision=resolve_precision(spec.precision, info.device, warn=main))
    try:
        for epoch in range(state.epoch, spec.epochs):
            summary = _run_epoch(ctx, state, epoch)
            if main:
                _checkpoint(ctx, state, summary)
            dist.barrier(info)
    finally:
        log.close()
        if ctx.board is not None:
            ctx.board.close()
    metrics = _finish(run_dir, spec, state, time.perf_counter() - t0) if main else {}
    dist.barrier(info)
    return TrainResult(run_dir, run_id, metrics, False, time.perf_counter() - t0, model.eval())


def _run_epoch(ctx: TrainContext, state: TrainState, epoch: int) -> dict[str, Any]:
    """One epoch of training (+ validation when scheduled); updates `state` in place."""
    spec, info = ctx.spec, ctx.info
    t_epoch = time.perf_counter()
    lr = ctx.lr_at(epoch)
    for group in ctx.optimizer.param_groups:
        group["lr"] = lr
    seed_everything(D.derive_seed("epoch", spec.seed, info.rank, epoch))
    ctx.train_set.set_epoch(epoch)
    ctx.train_batches.set_epoch(epoch)
    n_batches = len(ctx.train_batches)
    ctx.ddp_model.train()
    sums: dict[str, float] = {}
    bar = tqdm(ctx.train_loader, total=n_batches, desc=f"epoch {epoch + 1}/{spec.epochs}",
               disable=not ctx.show)
    for batch in bar:
        try:
            names, values = train_step(ctx, D.to_device(batch, info.device))
        except torch.cuda.OutOfMemoryError as exc:
            raise out_of_memory(ctx, state, epoch, exc) from None
        # the step's one host sync: the logged values (mean over ranks)
        terms = dict(zip(names, dist.mean_over_ranks(info, values).tolist(), strict=True))
        if not math.isfinite(terms["loss"]):
            raise TrainingDiverged(
                f"non-finite loss {terms['loss']} at epoch {epoch}, step {state.global_step} "
                f"(lr {lr:g}): the training diverged; lower --lr-values (or check the data); "
                + (f"the run resumes from last.pt ({state.epoch} epoch(s) done)" if state.epoch
                   else "no epoch was finished"))
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + v
        ctx.log.write({"kind": "step", "epoch": epoch, "step": state.global_step, "lr": lr,
                       **terms})
        if ctx.board is not None:
            for k, v in terms.items():
                ctx.board.add_scalar(f"train/{k}", v, state.global_step)
        state.global_step += 1
        bar.set_postfix(loss=f"{terms['loss']:.3f}")
    bar.close()
    n_steps = max(n_batches, 1)
    summary: dict[str, Any] = {"epoch": epoch, "lr": lr, "steps": n_batches,
                               "train_loss": sums.get("loss", math.nan) / n_steps,
                               "train": {k: v / n_steps for k, v in sums.items()}}
    val: ValResult | None = None
    if ctx.schedule.validates(epoch, spec.epochs):
        val = validate(ctx.model, ctx.val_loader, info, ctx.show, desc=f"val {epoch + 1}",
                       precision=ctx.precision)
        summary["val"] = val.metrics
        value = val.metrics.get(BEST_METRIC, math.nan)
        best = state.best
        if not _finite(value):  # never best: best stays the previous finite epoch, or none
            summary["non_finite"] = True
            if info.is_main:
                kept = (f"best stays epoch {best['epoch']}" if best["epoch"] >= 0
                        else "no best epoch yet")
                _say(logging.WARNING, f"epoch {epoch}: validation {BEST_METRIC} is {value} "
                                      f"(not finite), not a candidate for best; {kept}")
        elif ctx.schedule.eligible(epoch, spec.epochs) and (
                best["epoch"] < 0 or not math.isfinite(best["value"]) or value < best["value"]):
            state.best = {"epoch": epoch, "value": float(value), "metrics": val.metrics}
            summary["new_best"] = True
        if ctx.board is not None:
            for k, v in val.metrics.items():
                ctx.board.add_scalar(f"val/{k}", v, epoch)
    summary["best_epoch"] = state.best["epoch"]
    summary["hardware"] = machine_description()  # a resumed run may change machines
    summary["seconds"] = time.perf_counter() - t_epoch
    summary["val_scenarios"] = val.scenarios if (val is not None and info.is_main) else None
    resumed, ctx.resumed_from = ctx.resumed_from, None
    ctx.log.write({"kind": "epoch", **{k: v for k, v in summary.items()
                                       if k != "val_scenarios"},
                   **({"resumed_from": resumed} if resumed else {})})
    state.epoch = epoch + 1
    return summary


def step_losses(model: Predictor, ddp_model: torch.nn.Module, batch: Any, precision: str,
                info: dist.DistInfo) -> dict[str, torch.Tensor]:
    """Forward (in `precision`) and loss of one batch already on ``info.device``.

    Under DDP, a predictor with ``loss_terms`` (a `trajbench.losses.RatioLoss`: numerators and
    batch-wide counts) is normalised by the counts summed over the ranks, and each rank's loss
    is scaled by the world size (DDP averages gradients): N ranks then take exactly the step
    that one process takes on the global batch. A predictor with only ``loss`` is normalised
    per rank (each rank's own mean; the same optimisation only when every rank's normaliser is
    the same)."""
    with autocast(precision, info.device):
        forecast = ddp_model(batch)
    if precision != "fp32":
        forecast = upcast(forecast)  # the loss in fp32 (`trajbench.precision`)
    loss_terms = getattr(model, "loss_terms", None)
    if info.distributed and callable(loss_terms):
        ratio = loss_terms(forecast, batch)
        return ratio.combine(dist.sum_over_ranks(info, ratio.denominators()),
                             scale=float(info.world_size))
    return model.loss(forecast, batch)


def train_step(ctx: TrainContext, batch: Any) -> tuple[list[str], torch.Tensor]:
    """One optimiser step on `batch` (on the device): forward, loss, backward, Adam. Returns the
    loss names (sorted) and their values ``[n]`` (float64, detached, still on the device: no
    host sync here)."""
    losses = step_losses(ctx.model, ctx.ddp_model, batch, ctx.precision, ctx.info)
    ctx.optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    ctx.optimizer.step()
    names = sorted(losses)
    return names, torch.stack([losses[k].detach().double().reshape(()) for k in names])


class TrainingDiverged(ValueError, FloatingPointError):
    """A training step's loss is not finite (NaN or inf); a ValueError, so the CLI prints its
    message as one line (and a FloatingPointError, what it was before)."""


class OutOfDeviceMemory(ValueError):
    """A training step ran out of device memory (the message says what to change); a
    ValueError, so the CLI prints it as one line."""


def out_of_memory(ctx: TrainContext, state: TrainState, epoch: int,
                  exc: BaseException) -> OutOfDeviceMemory:
    """The one-line error of a step that ran out of device memory: where, the batch size,
    what to change, and where the run resumes (the checkpoints are written whole, at epoch
    ends, so the last one is safe)."""
    spec, info = ctx.spec, ctx.info
    first = first_line(exc, type(exc).__name__)
    fixes = []
    config = spec.predictor_config or {}
    if "checkpoint_fusion" in config and not config["checkpoint_fusion"]:
        fixes.append("--set checkpoint_fusion=true (recomputes the fusion activations: about "
                     "65 % less activation memory, about 20 % slower; same run id, so the run "
                     "resumes)")
    fixes.append("a smaller --batch-size (a new run)")
    resume = (f"the run resumes from last.pt ({state.epoch} epoch(s) done)" if state.epoch
              else "no epoch was finished, the run starts again")
    return OutOfDeviceMemory(
        f"out of memory on {info.device} at epoch {epoch}, step {state.global_step} (batch "
        f"{spec.batch_size // info.world_size} per process, {spec.batch_size} global): {first}; "
        f"try {' or '.join(fixes)}; {resume}")


def _checkpoint(ctx: TrainContext, state: TrainState, summary: dict[str, Any]) -> None:
    """Rank 0: val files, ``best.pt`` (if improved), ``last.pt``, milestone copy; all atomic."""
    run_dir, spec = ctx.run_dir, ctx.spec
    scenarios = summary.pop("val_scenarios", None)
    state.history.append(summary)
    ckpt = {
        "format": CHECKPOINT_FORMAT, "run_id": ctx.run_id, "predictor": spec.predictor,
        "predictor_config": spec.predictor_config, "epoch": state.epoch,
        "global_step": state.global_step, "lr": summary["lr"],
        "model": {k: v.detach().cpu() for k, v in ctx.model.state_dict().items()},
        "optimizer": ctx.optimizer.state_dict(), "best": state.best,
        "history": state.history, "world_size": spec.world_size, "rng": _rng_record(),
    }
    if scenarios is not None:
        text = dumps_strict(scenarios)
        if summary.get("new_best"):
            atomic_write_text(run_dir / "val_best.json", text)
        atomic_write_text(run_dir / "val_last.json", text)
    if summary.get("new_best"):
        save_checkpoint(run_dir / "best.pt", ckpt)
    save_checkpoint(run_dir / "last.pt", ckpt)
    if state.epoch in ctx.milestones:
        copy_durable(run_dir / "last.pt", run_dir / f"epoch_{state.epoch:03d}.pt")
