"""Typed requests: what a caller asks the engine to do, as plain frozen dataclasses.

`TrainRequest` and `EvalRequest` are the engine's API (`trajbench.engine.train`,
`trajbench.engine.evaluate`). The CLI builds them from argv, `reproduce` and `compare` build the
same objects directly, and ``reproduce --plan`` renders argv *from* them
(`trajbench.cli.requests.to_argv`), so a planned command and an in-process job are the same
request. Nothing here imports torch: building a request is cheap and side-effect free; the
engine resolves and checks it (predictor config, data layout, fingerprints) when it runs it.

Field values are JSON-able (paths as `Path`, sequences as tuples) so that a request
round-trips through argv exactly: ``from_argv(to_argv(r)) == r``.

``precision`` (`trajbench.precision`: ``fp32``, the default, strict; ``tf32``: TF32 matmuls and
convolutions on CUDA, fp32 on a CPU; ``bf16``: bfloat16 autocast with fp32 weights; ``auto``:
bf16 where it pays, `trajbench.precision.resolve`) stays as asked in the request; the engine
resolves ``auto`` on the machine that runs it, before the run id is computed.

``device`` is ``auto`` (CUDA when available, else the CPU), ``cpu``, ``cuda`` or ``cuda:N``
(`DEVICE_CHOICES`; checked here by name only, `trajbench.engine.distributed.pick_device` checks
it against the machine). ``workers`` None is the device's default number of DataLoader workers
(`trajbench.engine.data.default_workers`). ``deterministic`` turns on torch's deterministic
algorithms for the run (`trajbench.engine.determinism`). All three are runtime choices: they
never change a run id.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trajbench.config_fields import check_count
from trajbench.precision import PRECISIONS

#: mirror augmentation modes (None: no augmentation)
MIRROR_MODES = ("fixed", "reference")
#: validation schedules (`trajbench.engine.schedule.ValSchedule.named`)
VAL_SCHEDULES = ("auto", "every", "reference")
#: what ``--device`` takes (``cuda:N`` with any index N >= 0)
DEVICE_CHOICES = ("auto", "cpu", "cuda", "cuda:N")


def check_device(name: str) -> str:
    """`name` when it is one of `DEVICE_CHOICES` (by name: no torch, no hardware check), else a
    ValueError naming ``--device`` and the choices."""
    if isinstance(name, str):
        kind, sep, index = name.partition(":")
        if name in ("auto", "cpu", "cuda") or (kind == "cuda" and sep and index.isdigit()
                                                and index.isascii()):
            return name
    raise ValueError(f"--device {name!r}: use one of {', '.join(DEVICE_CHOICES)}")


def check_workers(workers: int | None) -> int | None:
    """`workers` when it is None or a count >= 0, else a ValueError naming ``--workers``."""
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or workers < 0):
        raise ValueError(f"--workers {workers!r}: a number of processes >= 0 (0 loads in the "
                         "main process), or leave it out for the device's default")
    return workers


def _check_precision(precision: str) -> None:
    if precision not in PRECISIONS:
        raise ValueError(f"unknown precision {precision!r}; use one of {', '.join(PRECISIONS)}")


@dataclass(frozen=True)
class TrainRequest:
    """Train (or resume, or skip when finished) one run of `predictor` on `dataset`.

    ``options`` are dataset-adapter options, ``overrides`` predictor-config fields; ``out`` is the
    run folder, ``workdir`` the shared folder of runs (default: ``out``'s parent) and ``cache``
    the feature-cache root (default: ``workdir/cache``). ``lr_milestones`` / ``lr_values`` replace
    the reference polyline schedule (None: the reference one). ``device``, ``threads``,
    ``workers`` (None: the device's default), ``deterministic``, ``keep_milestones``, ``force``
    and ``progress`` are runtime choices: they never change the run id. ``precision`` does (it
    changes the results): ``auto`` is resolved for ``device`` where the run runs, and a tf32 or
    bf16 run has another id than its fp32 twin (`RunSpec`).
    """

    predictor: str
    dataset: str
    root: Path
    seed: int
    out: Path
    options: dict[str, Any] = field(default_factory=dict)
    overrides: dict[str, Any] = field(default_factory=dict)
    epochs: int = 50
    batch_size: int = 16
    lr_milestones: tuple[float, ...] | None = None
    lr_values: tuple[float, ...] | None = None
    mirror: str | None = "fixed"
    val_schedule: str = "auto"
    precision: str = "fp32"
    limit_train: int | None = None
    limit_val: int | None = None
    workdir: Path | None = None
    cache: Path | None = None
    device: str = "auto"
    threads: int | None = None
    workers: int | None = None
    deterministic: bool = False
    keep_milestones: bool = True
    force: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        _check_precision(self.precision)
        check_device(self.device)
        check_workers(self.workers)
        for flag, value in (("--threads", self.threads), ("--limit-train", self.limit_train),
                            ("--limit-val", self.limit_val), ("--epochs", self.epochs),
                            ("--batch-size", self.batch_size)):
            check_count(flag, value)


@dataclass(frozen=True)
class EvalRequest:
    """Predict one split into a prediction store (``out/predictions.parquet``) and score it.

    Either ``run`` (a training run folder; its dataset, root and options are the defaults) or
    ``predictor`` + ``dataset`` + ``root`` for a predictor that needs no training. ``root``
    given with ``run`` reads the same data from another folder. ``limit``: only the first N
    scenarios of the split (None with ``run`` on ``val``: the run's own val limit).
    ``precision``: of the forward passes (``auto`` resolved for ``device`` where it runs); the
    store's provenance and ``metrics.json`` record the one that ran (and a run's training
    precision). ``device`` (default ``auto``), ``workers`` (None: the device's default),
    ``deterministic``, ``threads`` and ``progress`` are runtime choices. ``tracks``: the
    tracks the store keeps (``scored``: FOCAL and SCORED, what the protocols score; ``focal``;
    ``all``); ``store_coordinates``: the precision of its trajectories (``float32`` /
    ``float64``, `trajbench.evaluation.store_files`).
    """

    out: Path
    split: str = "val"
    run: Path | None = None
    checkpoint: str = "best"
    predictor: str | None = None
    dataset: str | None = None
    root: Path | None = None
    options: dict[str, Any] = field(default_factory=dict)
    overrides: dict[str, Any] = field(default_factory=dict)
    limit: int | None = None
    cache: Path | None = None
    batch_size: int = 16
    device: str = "auto"
    precision: str = "fp32"
    threads: int | None = None
    workers: int | None = None
    deterministic: bool = False
    progress: bool = True
    tracks: str = "scored"
    store_coordinates: str = "float32"

    def __post_init__(self) -> None:
        _check_precision(self.precision)
        check_device(self.device)
        if self.tracks not in ("scored", "focal", "all"):
            raise ValueError(f"--tracks must be scored, focal or all, got {self.tracks!r}")
        if self.store_coordinates not in ("float32", "float64"):
            raise ValueError(f"--store-coordinates must be float32 or float64, got "
                             f"{self.store_coordinates!r}")
        check_workers(self.workers)
        for flag, value in (("--threads", self.threads), ("--limit", self.limit),
                            ("--batch-size", self.batch_size)):
            check_count(flag, value)
        if self.run is None and not (self.predictor and self.dataset and self.root):
            raise ValueError("eval needs --run RUN_DIR, or --predictor, --dataset and --root")


Request = TrainRequest | EvalRequest
