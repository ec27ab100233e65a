"""Run specs, run ids, the run folder and its checkpoints.

A run is identified by the hash of its `RunSpec` (``run_hash``): everything that determines the
trained weights on a given device. Deliberately **not** hashed: ``root`` and path-valued adapter
options (``map_dir``), so the same data in another folder or machine gives the same run id; the
data enter the hash through ``data`` (per split, the relative file names and sizes, see
`trajbench.engine.data.data_fingerprint`). Runtime choices (device, threads, workers, progress
bars, cache location) are recorded in ``config.json`` under ``runtime`` but not hashed either;
nor are the predictor config's ``runtime_fields`` (DGFNet's ``checkpoint_fusion``, ``tile_rows``
and ``bucket_ratio``: a run resumes with them changed) or the number of processes
(``world_size`` is hashed as 1: ``batch_size`` is the global batch and the loss is normalised
over all ranks, so N ranks take the steps of one process; a planned job's id holds for any
world size).

Precision (`trajbench.precision`) changes the results, so it is part of the run's identity, with
one rule that keeps every fp32 run id what it was before precisions existed: ``precision`` is
hashed only when it is not ``"fp32"`` (`hashed_fields` leaves it out for fp32, so an fp32 spec
and a spec written without the field hash alike, and a ``bf16`` run gets an id of its own). A
spec always holds a concrete precision (``fp32`` / ``bf16``): ``auto`` is resolved for the
training device before the spec is made (`trajbench.engine.api.resolve_train`), so the run id
says what actually ran.

Run folder::

    RUN_DIR/config.json     {"run_id", "spec": RunSpec, "hash_excludes", "runtime"}
    RUN_DIR/log.jsonl       one JSON object a line: {"kind": "step" | "epoch", "epoch", ...}
    RUN_DIR/last.pt         checkpoint after the last completed epoch (resume point)
    RUN_DIR/best.pt         checkpoint of the best epoch (lowest val brier_min_fde_k6)
    RUN_DIR/epoch_XXX.pt    copies after XXX completed epochs (20/40/60/80 %), optional; with
                            best.pt the fallbacks when last.pt does not load
                            (`find_resume_checkpoint` has the rule)
    RUN_DIR/val_last.json   per-scenario focal metrics of the last validation (and val_best.json)
    RUN_DIR/metrics.json    best epoch, best and final val metrics, per-epoch history
    RUN_DIR/DONE            written last (contains the run id): the run is finished
    RUN_DIR/.lock           advisory lock of the process training the run (`trajbench.locks`)

The JSON files are strict JSON (`trajbench.evaluation.results.dumps_strict`): a non-finite value
is written as null and listed under the document's ``non_finite_values`` key
(`restore_non_finite` puts it back); ``metrics.json`` lists the epochs whose validation metric was
not finite (never best) under ``non_finite_epochs``.

Checkpoint format (`CHECKPOINT_FORMAT`; ``torch.save`` of a dict of tensors and plain types, so
``torch.load(path, weights_only=True)`` reads it)::

    {"format", "run_id", "predictor", "predictor_config": dict,
     "epoch": completed epochs, "global_step": optimizer steps so far, "lr": LR of the last epoch,
     "model": state_dict, "optimizer": Adam state_dict,
     "best": {"epoch": int (-1: none yet), "value": float, "metrics": dict | None},
     "history": [per-epoch summaries], "world_size": int,
     "rng": {"torch": ByteTensor, "numpy": list, "python": list}  (rank 0, informational: every
            epoch reseeds torch / numpy / random from (seed, rank, epoch))}

A checkpoint that cannot be used (unreadable, not a trajbench checkpoint, another run's) raises
`CheckpointError`, a ValueError whose message names the file.
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import torch

from trajbench.config_fields import first_line
from trajbench.evaluation.results import restore_non_finite
from trajbench.forecast import Predictor
from trajbench.io import atomic_write_text, replace_from_temp, stable_digest
from trajbench.registry import PREDICTORS

SPEC_FORMAT = "trajbench-run/1"
CHECKPOINT_FORMAT = "trajbench-checkpoint/1"
#: spec fields left out of the run hash (see the module docstring)
HASH_EXCLUDES = ("root",)
#: adapter options that name local paths (left out of the run hash)
PATH_OPTIONS = ("map_dir",)
RUN_FILES = ("config.json", "log.jsonl", "last.pt", "best.pt", "metrics.json", "DONE",
             "val_last.json", "val_best.json")


class RunMismatchError(ValueError):
    """The run folder belongs to another run spec."""


@dataclass(frozen=True)
class RunSpec:
    """Everything that determines a training run (JSON-serialisable; see `run_hash`)."""

    predictor: str
    predictor_config: dict[str, Any]
    dataset: str
    root: str
    options: dict[str, Any]
    layout: str
    feature_config: dict[str, Any]
    data: dict[str, str]
    seed: int
    epochs: int
    batch_size: int
    lr: dict[str, Any]
    optimizer: dict[str, Any] = field(
        default_factory=lambda: {"name": "adam", "betas": [0.9, 0.999], "weight_decay": 0.0})
    mirror: str | None = "fixed"
    mirror_prob: float = 0.3
    val_schedule: dict[str, Any] = field(default_factory=dict)
    limit_train: int | None = None
    limit_val: int | None = None
    world_size: int = 1
    #: ``fp32`` or ``bf16`` (hashed only when not fp32, see the module docstring)
    precision: str = "fp32"
    format: str = SPEC_FORMAT

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunSpec:
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


def hashed_fields(spec: RunSpec) -> dict[str, Any]:
    """The part of `spec` that determines the result (module docstring): without root and
    path-valued options, without ``precision`` when it is fp32 (fp32 run ids predate
    precisions), with ``world_size`` as 1 (the batch size is global and the loss normalised
    over all ranks, `trajbench.engine.loop.step_losses`) and without the predictor config's
    runtime fields (`hashed_predictor_config`)."""
    data = spec.to_dict()
    for key in HASH_EXCLUDES:
        data.pop(key, None)
    if data.get("precision") == "fp32":
        data.pop("precision")
    data["options"] = {k: v for k, v in data["options"].items() if k not in PATH_OPTIONS}
    data["world_size"] = 1
    data["predictor_config"] = hashed_predictor_config(spec.predictor, spec.predictor_config)
    return data


def hashed_predictor_config(predictor: str, config: dict[str, Any]) -> dict[str, Any]:
    """`config` as it enters the run id: the fields that the predictor's config class lists in
    ``runtime_fields`` (they change how the work is done, not the function: DGFNet's
    ``checkpoint_fusion``, ``tile_rows``, ``bucket_ratio``) are left out, except those it lists
    in ``hashed_at_default`` (fields that entered run ids before they became runtime choices),
    which are hashed at their default value so that old run ids stay what they were."""
    config_class = PREDICTORS.get(predictor).config if predictor in PREDICTORS else None
    runtime = getattr(config_class, "runtime_fields", ())
    if not runtime or not config or not dataclasses.is_dataclass(config_class):
        return dict(config)
    at_default = getattr(config_class, "hashed_at_default", ())
    defaults = {f.name: f.default for f in dataclasses.fields(config_class)}
    out = {}
    for key, value in config.items():
        if key in at_default:
            out[key] = defaults[key]
        elif key not in runtime:
            out[key] = value
    return out


def run_hash(spec: RunSpec) -> str:
    """The run id: `stable_digest` (16 hex digits) of `hashed_fields` (module docstring)."""
    return stable_digest(hashed_fields(spec))


def spec_diff(a: RunSpec, b: RunSpec) -> list[str]:
    """Names of the hashed fields where two specs differ."""
    da, db = (json.loads(json.dumps(hashed_fields(s))) for s in (a, b))  # tuples → lists
    return sorted(k for k in set(da) | set(db) if da.get(k) != db.get(k))


def config_from_dict(config_class: type | None, data: dict[str, Any]):
    """Rebuild a predictor config dataclass from `dataclasses.asdict` output (lists → tuples
    where the field's default is a tuple)."""
    if config_class is None:
        return None
    kwargs = {}
    for f in dataclasses.fields(config_class):
        if f.name not in data or not f.init:
            continue
        value = data[f.name]
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING \
            else f.default
        if isinstance(default, tuple) and isinstance(value, list):
            value = tuple(value)
        kwargs[f.name] = value
    return config_class(**kwargs)


def build_predictor(name: str, config: dict[str, Any] | None = None) -> Predictor:
    """Predictor ``name`` built from a config dict (default config when None).

    Registered factories build `Predictor` subclasses; the result is not checked at runtime, so
    a plugin's ``nn.Module`` with the same ``forward``/``loss`` methods keeps working.
    """
    entry = PREDICTORS.get(name)
    if config is None or entry.config is None:
        return cast(Predictor, entry.build())
    return cast(Predictor, entry.build(config_from_dict(entry.config, config)))


# ---- config.json, DONE ----------------------------------------------------------------------

def read_config(run_dir: Path) -> dict[str, Any] | None:
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        return None
    return json.loads(path.read_text())


def write_config(run_dir: Path, spec: RunSpec, runtime: dict[str, Any]) -> None:
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    atomic_write_text(Path(run_dir) / "config.json", json.dumps({
        "run_id": run_hash(spec), "spec": spec.to_dict(),
        "hash_excludes": [*HASH_EXCLUDES, *(f"options.{k}" for k in PATH_OPTIONS)],
        "runtime": runtime}, indent=2))


def is_done(run_dir: str | Path) -> bool:
    """Whether ``RUN_DIR`` holds a finished run (``DONE`` and ``metrics.json`` present)."""
    run_dir = Path(run_dir)
    return (run_dir / "DONE").is_file() and (run_dir / "metrics.json").is_file()


def find_run(workdir: str | Path, spec: RunSpec | str, done_only: bool = False) -> Path | None:
    """A run folder below `workdir` (up to two levels deep) whose run id is `spec`'s (or the
    given id); finished runs first. None when there is none."""
    run_id = spec if isinstance(spec, str) else run_hash(spec)
    found = []
    for pattern in ("*/config.json", "*/*/config.json"):
        for path in sorted(Path(workdir).glob(pattern)):
            try:
                if json.loads(path.read_text()).get("run_id") == run_id:
                    found.append(path.parent)
            except (OSError, json.JSONDecodeError):
                continue
    done = [p for p in found if is_done(p)]
    if done_only:
        return done[0] if done else None
    candidates = done or found
    return candidates[0] if candidates else None


def check_run_dir(run_dir: Path, spec: RunSpec) -> None:
    """Raise `RunMismatchError` when ``RUN_DIR/config.json`` belongs to another spec."""
    existing = read_config(run_dir)
    if existing is None or existing.get("run_id") == run_hash(spec):
        return
    try:
        diff = ", ".join(spec_diff(RunSpec.from_dict(existing["spec"]), spec)) or "format"
    except (KeyError, TypeError):
        diff = "unreadable spec"
    raise RunMismatchError(
        f"{run_dir} holds run {existing.get('run_id')} (a different spec: {diff} differ), "
        f"not run {run_hash(spec)}; choose another --out, or pass --force to discard it")


def clear_run_dir(run_dir: Path) -> None:
    """Delete a run's files (for ``--force``)."""
    run_dir = Path(run_dir)
    for name in RUN_FILES:
        (run_dir / name).unlink(missing_ok=True)
    for path in run_dir.glob("epoch_*.pt"):
        path.unlink()
    shutil.rmtree(run_dir / "tb", ignore_errors=True)


# ---- checkpoints ----------------------------------------------------------------------------

def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """``torch.save`` to a temp file, fsync, rename: a kill leaves the old or the new file."""
    replace_from_temp(Path(path), lambda tmp: torch.save(state, tmp))


def copy_durable(src: Path, dst: Path) -> None:
    replace_from_temp(Path(dst), lambda tmp: shutil.copyfile(src, tmp))


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: unreadable (empty, truncated, garbage), not a trajbench
    training checkpoint (a plain state_dict, a pickled module), or another run's. The message
    names the file: ``PATH: reason``. ``path`` and ``reason`` are kept as attributes."""

    def __init__(self, path: str | Path, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = Path(path)
        self.reason = reason


#: what every trajbench training checkpoint holds (module docstring)
CHECKPOINT_KEYS = ("run_id", "epoch", "global_step", "model", "optimizer", "best", "history")
_ZIP_MAGIC = b"PK\x03\x04"


def _unreadable_reason(path: Path, exc: Exception) -> str:
    """Why ``torch.load(path, weights_only=True)`` failed, in trajbench's words (torch's own
    message is not repeated: it suggests ``weights_only=False``, which trajbench never uses)."""
    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError:
        size, head = -1, b""
    if size == 0:
        return "empty file (0 bytes): not a usable checkpoint"
    global_name = re.search(r"Unsupported global: GLOBAL ([\w.]+)", str(exc))
    if global_name:
        return (f"holds Python objects ({global_name.group(1)}), not only tensors and plain "
                "types: not a trajbench training checkpoint (trajbench loads checkpoints with "
                "weights_only=True and never runs code from them)")
    if head == _ZIP_MAGIC:
        return f"truncated or damaged checkpoint (an incomplete torch archive of {size} bytes)"
    return f"not a torch checkpoint file (unrecognised content, {size} byte{'s' * (size != 1)})"


def load_checkpoint(path: str | Path, run_id: str | None = None) -> dict[str, Any]:
    """A trajbench training checkpoint (``torch.load(..., weights_only=True)``, on the CPU).

    Raises `CheckpointError` (a ValueError naming the file) when the file cannot be read, is not
    a trajbench checkpoint (e.g. a plain state_dict) or, given `run_id`, belongs to another run;
    FileNotFoundError when it is missing. Other OSErrors (permissions, I/O) pass through.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except OSError:
        raise
    except Exception as exc:  # RuntimeError, UnpicklingError, EOFError, KeyError, ... by content
        raise CheckpointError(path, _unreadable_reason(path, exc)) from None
    if not isinstance(state, dict):
        raise CheckpointError(path, f"holds a {type(state).__name__}, not a trajbench training "
                                    f"checkpoint ({CHECKPOINT_FORMAT})")
    if state.get("format") != CHECKPOINT_FORMAT:
        if "format" in state:
            what = f"format {state['format']!r}, this trajbench reads {CHECKPOINT_FORMAT}"
        elif state and all(isinstance(v, torch.Tensor) for v in state.values()):
            what = f"a plain state_dict, not a trajbench training checkpoint ({CHECKPOINT_FORMAT})"
        else:
            what = f"not a trajbench training checkpoint (no format {CHECKPOINT_FORMAT})"
        raise CheckpointError(path, what)
    missing = [k for k in CHECKPOINT_KEYS if k not in state]
    if missing:
        raise CheckpointError(path, f"damaged trajbench checkpoint: no {', '.join(missing)}")
    if run_id is not None and state["run_id"] != run_id:
        raise CheckpointError(path, f"belongs to run {state['run_id']}, not run {run_id} "
                                    "(another run's checkpoint)")
    return state


def checkpoint_path(run_dir: str | Path, checkpoint: str | Path = "best") -> Path:
    """``RUN_DIR/best.pt`` or ``RUN_DIR/last.pt`` for ``"best"`` / ``"last"``, else the path."""
    if str(checkpoint) in ("best", "last"):
        return Path(run_dir) / f"{checkpoint}.pt"
    return Path(checkpoint)


@dataclass(frozen=True)
class ResumePoint:
    """Where `find_resume_checkpoint` says a run continues.

    ``path``/``state``: the checkpoint chosen (None: start from epoch 0); ``rejected``: the
    ``(path, reason)`` of every checkpoint tried that did not load (``best.pt`` included, which
    is checked on every resume); ``restored_best``: the checkpoint copied over an unreadable
    ``best.pt`` (same run, same epoch), else None."""

    path: Path | None
    state: dict[str, Any] | None
    rejected: list[tuple[Path, str]]
    restored_best: Path | None = None

    @property
    def fallback(self) -> bool:
        """Whether the run resumes from another checkpoint than ``last.pt``."""
        return self.path is not None and self.path.name != "last.pt"


def milestone_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """``(epochs completed, path)`` of the ``epoch_XXX.pt`` copies, newest first."""
    found = []
    for path in Path(run_dir).glob("epoch_*.pt"):
        digits = path.stem.removeprefix("epoch_")
        if digits.isdigit():
            found.append((int(digits), path))
    return sorted(found, reverse=True)


def _try_load(path: Path, run_id: str, rejected: list[tuple[Path, str]],
              epoch: int | None = None) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        state = load_checkpoint(path, run_id)
    except CheckpointError as exc:
        rejected.append((path, exc.reason))
        return None
    if epoch is not None and int(state["epoch"]) != epoch:
        rejected.append((path, f"holds epoch {state['epoch']}, its name says {epoch}"))
        return None
    return state


def find_resume_checkpoint(run_dir: str | Path, run_id: str) -> ResumePoint:
    """The checkpoint an interrupted run `run_id` resumes from (rank 0 decides, see the loop).

    The rule: ``last.pt`` when it loads and belongs to the run. Otherwise the newest checkpoint
    of the run that loads: the ``epoch_XXX.pt`` copies newest first (the first that loads), and
    ``best.pt`` only when it is this run's and its epoch is newer than that copy's (``best.pt``
    is a full training state too, written from the same dict as that epoch's ``last.pt``).
    Nothing loads, or nothing is there: start from epoch 0. Every epoch reseeds torch, numpy
    and random from ``(seed, rank, epoch)``, so resuming from any of them is exact. Every file
    that fails (`CheckpointError`) is listed in ``rejected``; other OSErrors than a missing file
    stop the run (a set-up problem, not a damaged file).

    When ``best.pt`` does not load but a loadable checkpoint holds the best epoch, that one is
    copied over ``best.pt`` (``restored_best``), so that the finished run has its best weights.
    """
    run_dir = Path(run_dir)
    rejected: list[tuple[Path, str]] = []
    last, best_path = run_dir / "last.pt", run_dir / "best.pt"
    chosen: Path | None = None
    best_loads: bool | None = None  # None: not tried
    state = _try_load(last, run_id, rejected)
    if state is not None:
        chosen = last
    else:
        for epoch, path in milestone_checkpoints(run_dir):
            state = _try_load(path, run_id, rejected, epoch)
            if state is not None:
                chosen = path
                break
        best = _try_load(best_path, run_id, rejected)
        best_loads = best is not None or not best_path.is_file()
        if best is not None and (state is None or int(best["epoch"]) > int(state["epoch"])):
            state, chosen = best, best_path
    restored = None
    if state is not None and int(state["best"]["epoch"]) >= 0 and best_path.is_file():
        if best_loads is None:
            best_loads = _try_load(best_path, run_id, rejected) is not None
        if not best_loads:
            restored = _restore_best(run_dir, run_id, int(state["best"]["epoch"]) + 1)
    return ResumePoint(chosen, state, rejected, restored)


def _restore_best(run_dir: Path, run_id: str, epochs_done: int) -> Path | None:
    """Copy a loadable checkpoint of the run after `epochs_done` epochs over ``best.pt``."""
    for path in [run_dir / "last.pt", *(p for e, p in milestone_checkpoints(run_dir)
                                        if e == epochs_done)]:
        try:
            if int(load_checkpoint(path, run_id)["epoch"]) != epochs_done:
                continue
        except (CheckpointError, FileNotFoundError):
            continue
        copy_durable(path, run_dir / "best.pt")
        return path
    return None


@dataclass(frozen=True)
class RunInfo:
    """What `load_model` read besides the weights: the run, its spec and the checkpoint.

    ``epoch``: epochs completed at the checkpoint; ``best``: the checkpoint's best-epoch record;
    ``metrics``: the run's ``metrics.json`` (training summary) when the run finished, else None.
    """

    run_id: str
    run_dir: Path
    spec: RunSpec
    checkpoint: Path
    epoch: int
    best: dict[str, Any] | None
    metrics: dict[str, Any] | None


def load_model(run_dir: str | Path, checkpoint: str | Path = "best",
               device: str | torch.device = "cpu",
               overrides: dict[str, Any] | None = None) -> tuple[Predictor, RunInfo]:
    """The trained predictor of ``RUN_DIR`` (eval mode) and its `RunInfo`.

    `checkpoint`: ``"best"``, ``"last"`` or a checkpoint path. A folder written by an older
    trajbench loads when its spec has the fields of this version's `RunSpec`; otherwise it is
    refused with a message naming the folder. A checkpoint that is unreadable, not a trajbench
    checkpoint or another run's raises `CheckpointError` naming the file. `overrides`
    (``eval --run R --set K=V``) change the run's predictor config before the weights are
    loaded: names and types are checked, and one that changes the trained parameters (their
    names or shapes) is refused in one line (ValueError); `RunInfo.spec` stays the run's.
    """
    run_dir = Path(run_dir)
    config = read_config(run_dir)
    if config is None:
        raise FileNotFoundError(f"{run_dir}: no config.json (not a trajbench run folder)")
    try:
        spec = RunSpec.from_dict(config["spec"])
        run_id = str(config["run_id"])
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{run_dir}/config.json: not a run spec this trajbench can read "
                         f"({exc}); re-train the run") from None
    path = checkpoint_path(run_dir, checkpoint)
    state = load_checkpoint(path, run_id)  # another run's checkpoint is refused
    config = dict(spec.predictor_config)
    if overrides:
        config.update(PREDICTORS.get(spec.predictor).check(dict(overrides)))
    model = build_predictor(spec.predictor, config)
    try:
        model.load_state_dict(state["model"])
    except (RuntimeError, TypeError, AttributeError) as exc:
        first = first_line(exc, type(exc).__name__)
        if overrides:
            keys = ", ".join(f"--set {k}" for k in overrides)
            raise ValueError(f"{keys}: changes the trained parameters of {run_dir} ({first}); "
                             "eval --run applies only settings that keep the run's weights"
                             ) from None
        raise CheckpointError(path, f"its weights do not fit predictor {spec.predictor!r} of "
                                    f"the run ({first})") from None
    model.to(device).eval()
    metrics_path = run_dir / "metrics.json"
    metrics = (restore_non_finite(json.loads(metrics_path.read_text()))
               if metrics_path.is_file() else None)
    return model, RunInfo(run_id, run_dir, spec, path, int(state["epoch"]), state.get("best"),
                          metrics)


# ---- resolving a spec -----------------------------------------------------------------------

def make_spec(predictor: str, dataset: str, root: str | Path, *, seed: int,
              options: dict[str, Any] | None = None, overrides: dict[str, Any] | None = None,
              epochs: int = 50, batch_size: int = 16,
              lr_milestones: list[float] | None = None, lr_values: list[float] | None = None,
              mirror: str | None = "fixed", mirror_prob: float = 0.3,
              val_schedule: str = "auto", limit_train: int | None = None,
              limit_val: int | None = None, world_size: int = 1,
              precision: str = "fp32") -> RunSpec:
    """Resolve and check a run: predictor config, layouts, schedules and data fingerprints.

    `precision` must be concrete (``fp32`` / ``bf16``; `trajbench.precision.resolve` turns
    ``auto`` into one). Raises ValueError for a predictor without trainable parameters, a
    predictor whose layout differs from the data's, an unknown config key, a batch not divisible
    by the world size, or an unresolved precision. Writes nothing.
    """
    from trajbench.engine.data import data_fingerprint
    from trajbench.engine.schedule import (
        REFERENCE_MILESTONES,
        REFERENCE_VALUES,
        PolylineLR,
        ValSchedule,
    )
    from trajbench.features.config import FeatureConfig
    from trajbench.precision import CONCRETE
    from trajbench.registry import build_adapter

    if precision not in CONCRETE:
        raise ValueError(f"precision {precision!r} is not one of {', '.join(CONCRETE)}: resolve "
                         "it (trajbench.precision.resolve) before it enters a run spec")
    entry = PREDICTORS.get(predictor)
    config = None
    if entry.config is not None:
        try:
            config = entry.config(**entry.check(dict(overrides or {})))
        except TypeError as exc:
            known = ", ".join(f.name for f in dataclasses.fields(entry.config))
            raise ValueError(f"predictor {predictor!r}: bad --set ({exc}); "
                             f"fields: {known}") from None
    model = entry.build(config) if config is not None else entry.build()
    if not any(p.requires_grad for p in model.parameters()):
        raise ValueError(f"predictor {predictor!r} has no trainable parameters: nothing to "
                         "train; evaluate it directly instead")
    if epochs < 1 or batch_size < 1:
        raise ValueError("epochs and batch size must be >= 1")
    if batch_size % world_size:
        raise ValueError(f"global batch size {batch_size} is not divisible by the world size "
                         f"{world_size}; the per-rank batch is batch_size / world_size")
    if mirror not in (None, "fixed", "reference"):
        raise ValueError(f"unknown mirror mode {mirror!r}; use fixed, reference or none")
    options = dict(options or {})
    adapter = build_adapter(dataset, options)
    layouts = {s: adapter.data_format(Path(root), s) for s in ("train", "val")}
    if layouts["train"] != layouts["val"]:
        raise ValueError(f"train and val splits differ in layout: {layouts}")
    layout = layouts["train"]
    model_layout = getattr(model, "layout", None)
    if model_layout is not None and model_layout != layout:
        hint_of = getattr(entry.config, "layout_hint", None)  # a config class may offer one
        hint = hint_of(layout) if hint_of is not None else ""
        raise ValueError(f"predictor {predictor!r} needs the {model_layout} layout, but "
                         f"dataset {dataset!r} at {root} has the {layout} layout"
                         + (f"; for {layout} data give it these sizes: {hint}" if hint else ""))
    lr = PolylineLR(tuple(lr_milestones or REFERENCE_MILESTONES),
                    tuple(lr_values or REFERENCE_VALUES))
    data = {"train": data_fingerprint(adapter, root, "train", limit_train),
            "val": data_fingerprint(adapter, root, "val", limit_val)}
    return RunSpec(
        predictor=predictor,
        predictor_config=dataclasses.asdict(config) if config is not None else {},
        dataset=dataset, root=str(Path(root).resolve()), options=options, layout=layout,
        feature_config=FeatureConfig.for_dataset(layout).to_dict(), data=data, seed=int(seed),
        epochs=int(epochs), batch_size=int(batch_size), lr=lr.to_dict(), mirror=mirror,
        mirror_prob=float(mirror_prob),
        val_schedule=ValSchedule.named(val_schedule, epochs).to_dict(),
        limit_train=limit_train, limit_val=limit_val, world_size=int(world_size),
        precision=precision)
