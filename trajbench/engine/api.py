"""The engine's entry points: `train` (a `TrainRequest`) and `evaluate` (an `EvalRequest`).

Both resolve the request (registry names, adapter, data layout, run spec) and run it through
the same code whether the caller is the CLI, ``reproduce`` / ``compare`` or a cluster job, on
the machine that runs it: the device name goes through
`trajbench.engine.distributed.pick_device`, and the precision (``auto`` included) is resolved
for that device here, so that a job planned elsewhere gets what its own hardware supports; the
run spec, ``metrics.json`` and the store's provenance record the precision that ran. A run holds
the precision's TF32 flags (`trajbench.precision.tf32_flags`) from start to end, so its backward
passes run in the same matmul precision as the forward passes; ``deterministic`` turns on
torch's deterministic algorithms first (`trajbench.engine.determinism`), and both are put back
as they were when the call returns.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any

import torch

from trajbench.engine.determinism import set_deterministic
from trajbench.engine.distributed import env_world, init_distributed, pick_device, shutdown
from trajbench.engine.loop import TrainResult, train_run
from trajbench.engine.predict import EvalResult, evaluate_model
from trajbench.engine.requests import EvalRequest, TrainRequest
from trajbench.engine.runs import RunSpec, load_model, make_spec
from trajbench.evaluation.store import Provenance
from trajbench.features.config import FeatureConfig
from trajbench.io import stable_digest
from trajbench.precision import CONCRETE, tf32_flags
from trajbench.precision import resolve as resolve_precision
from trajbench.registry import PREDICTORS, build_adapter


def resolve_train(request: TrainRequest, world_size: int | None = None, *,
                  precision: str | None = None) -> RunSpec:
    """The `RunSpec` of `request` (checks predictor, data and recipe; writes nothing).

    `world_size`: the number of processes (default: from the torchrun environment). The
    precision is resolved for ``request.device`` here (``auto`` → what this machine's hardware
    supports), so the run id says what runs; a planner gives the concrete `precision` it
    expects on the target machine instead (`trajbench.precision.resolve_for_target`)."""
    if world_size is None:
        _, world_size, _ = env_world()
    if precision is None:
        precision = resolve_precision(request.precision, request.device)
    elif precision not in CONCRETE:
        raise ValueError(f"resolve_train needs a concrete precision ({', '.join(CONCRETE)}), "
                         f"not {precision!r}")
    return make_spec(
        request.predictor, request.dataset, request.root, seed=request.seed,
        options=dict(request.options), overrides=dict(request.overrides), epochs=request.epochs,
        batch_size=request.batch_size,
        lr_milestones=list(request.lr_milestones) if request.lr_milestones else None,
        lr_values=list(request.lr_values) if request.lr_values else None,
        mirror=request.mirror, val_schedule=request.val_schedule,
        limit_train=request.limit_train, limit_val=request.limit_val, world_size=world_size,
        precision=precision)


def train(request: TrainRequest) -> TrainResult:
    """Train (or resume, or skip when finished) the run of `request` in ``request.out``.

    Under torchrun every process calls this with the same request; the process group is set up
    and torn down here. ``request.workers`` None leaves the number of DataLoader workers to the
    device's default (`trajbench.engine.data.default_workers`)."""
    with _deterministic(request.deterministic):
        spec = resolve_train(request)
        info = init_distributed(request.device)
        try:
            with tf32_flags(spec.precision, info.device):
                return train_run(spec, request.out, workdir=request.workdir,
                                 cache_root=request.cache, threads=request.threads,
                                 progress=request.progress,
                                 keep_milestones=request.keep_milestones, force=request.force,
                                 num_workers=request.workers, info=info)
        finally:
            shutdown(info)


@contextlib.contextmanager
def _deterministic(enabled: bool) -> Iterator[None]:
    """Deterministic algorithms for the duration when `enabled` (restored after); else nothing."""
    if not enabled:
        yield
        return
    previous = set_deterministic(True)
    try:
        yield
    finally:
        previous.restore()


def horizon_overrides(predictor: str, overrides: dict[str, Any], layout: str) -> dict[str, Any]:
    """The overrides an evaluation without a run needs for data of `layout`: a predictor with a
    ``future_steps`` field predicts the data's horizon (AV1 30, AV2 60 steps) unless the
    overrides set it; a predictor whose config class offers ``layout_sizes(layout)`` (DGFNet:
    input widths, observed / future steps, FPN scales) gets those sizes where they differ from
    its defaults, unless the overrides set any of them (then a mismatch is refused with the
    values to give)."""
    config = PREDICTORS.get(predictor).config
    out = dict(overrides)
    if not is_dataclass(config):
        return out
    defaults = {f.name: f.default for f in fields(config)}
    if "future_steps" in defaults and "future_steps" not in out:
        out["future_steps"] = FeatureConfig.for_dataset(layout).future_steps
    sizes_of = getattr(config, "layout_sizes", None)
    sizes = sizes_of(layout) if callable(sizes_of) else {}
    if sizes and not set(sizes) & set(out):
        out.update({k: v for k, v in sizes.items() if defaults.get(k) != v})
    return out


def evaluation_id(predictor: str, config: dict[str, Any], feature_config: dict[str, Any],
                  data: str, seed: int, split: str, precision: str = "fp32") -> str:
    """The id of an evaluation without a training run: the hash of what determines its result
    (resolved predictor config, feature config, data fingerprint, seed, split, and the concrete
    precision when it is not fp32: fp32 ids are the ones from before precisions existed)."""
    fields_: dict[str, Any] = {"predictor": predictor, "config": config,
                               "feature_config": feature_config, "data": data, "seed": seed,
                               "split": split}
    if precision != "fp32":
        fields_["precision"] = precision
    return stable_digest(fields_)


def evaluate(request: EvalRequest) -> EvalResult:
    """Predict ``request.split`` into ``request.out/predictions.parquet`` and score it.

    With ``run``: the run's predictor at ``checkpoint``, on the run's dataset (``root`` may point
    to the same data elsewhere). Without: ``predictor`` built from its defaults plus
    ``overrides`` (the data's horizon for training-free predictors). The forward passes run in
    ``request.precision`` resolved for ``request.device``; the provenance (in the store and in
    ``metrics.json``) records it under ``extra["precision"]``, a run's training precision under
    ``extra["train_precision"]`` (and ``extra["deterministic"]`` when it was on).
    ``request.workers`` None: the device's default number of DataLoader workers."""
    with _deterministic(request.deterministic):
        _, _, local_rank = env_world()
        device = pick_device(request.device, local_rank)
        precision = resolve_precision(request.precision, device)
        with tf32_flags(precision, device):
            return _evaluate(request, device, precision)


def _evaluate(request: EvalRequest, device: torch.device, precision: str) -> EvalResult:
    if request.threads:
        torch.set_num_threads(request.threads)
    out = Path(request.out)
    noted = {"deterministic": True} if request.deterministic else {}
    if request.run is not None:
        overrides = dict(request.overrides)
        model, info = load_model(request.run, request.checkpoint, device=device,
                                 overrides=overrides)
        spec = info.spec
        adapter = build_adapter(spec.dataset, {**spec.options, **request.options})
        root = Path(request.root or spec.root)
        limit = request.limit
        if limit is None and request.split == "val" and spec.limit_val is not None:
            limit = spec.limit_val
            print(f"note: scoring the first {limit} val scenarios, as the run {request.run} "
                  "was validated on (--limit N to change)")
        changed = {"overrides": overrides} if overrides else {}
        if request.options:
            changed["options"] = {k: str(v) for k, v in request.options.items()}
        provenance = Provenance(spec.dataset, request.split, spec.predictor,
                                run_id=info.run_id, checkpoint=str(info.checkpoint),
                                config_hash=stable_digest({"run": info.run_id, **changed}, 12)
                                if changed else info.run_id,
                                extra={"epoch": info.epoch, "seed": spec.seed,
                                       "precision": precision,
                                       "train_precision": spec.precision, **changed, **noted})
        cache = Path(request.cache) if request.cache else Path(request.run).resolve().parent / \
            "cache"
    else:
        assert request.predictor and request.dataset and request.root  # EvalRequest checks
        adapter = build_adapter(request.dataset, request.options)
        root = Path(request.root)
        layout = adapter.data_format(root, request.split)
        overrides = horizon_overrides(request.predictor, dict(request.overrides), layout)
        entry = PREDICTORS.get(request.predictor)
        model = entry.build(**overrides)
        model_layout = getattr(model, "layout", None)
        if model_layout is not None and model_layout != layout:
            hint_of = getattr(entry.config, "layout_hint", None)
            hint = hint_of(layout) if callable(hint_of) else ""
            raise ValueError(f"predictor {request.predictor!r} with these --set sizes needs the "
                             f"{model_layout} layout, but {root}/{request.split} holds {layout} "
                             "data" + (f"; give it these sizes: {hint}" if hint else ""))
        if any(p.requires_grad for p in model.parameters()):
            print(f"note: {request.predictor} is evaluated with untrained (random) weights")
        limit = request.limit
        provenance = Provenance(request.dataset, request.split, request.predictor,
                                config_hash=stable_digest(
                                    {"predictor": request.predictor, "overrides": overrides},
                                    12), extra={"precision": precision, **noted})
        cache = Path(request.cache) if request.cache else out.resolve().parent / "cache"
    return evaluate_model(model, provenance, adapter, root, out, cache, limit,
                          request.batch_size, device, progress=request.progress,
                          precision=precision, num_workers=request.workers,
                          tracks=request.tracks, coordinates=request.store_coordinates)
