"""Prediction: a predictor over a split → a prediction store (city frame) and its metrics.

`predict_store` runs a model over a feature cache in batches and keeps every real agent's K
trajectories (converted once by `trajbench.forecast.forecast_to_city`) with provenance.
`evaluate_model` adds the data preparation (preprocess the split into the shared cache) and the
scoring (`trajbench.evaluation.scoring`) against ground truth read by the dataset adapter
(`trajbench.evaluation.ground_truth`), and writes ``OUT/predictions.parquet`` and
``OUT/metrics.json`` atomically. A split without futures (a test split) gets a store and no
metrics. ``precision`` (concrete: ``fp32`` / ``bf16``) is that of the forward passes
(`trajbench.precision.autocast`); the outputs are converted to fp32 / fp64 before they are
stored.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from trajbench.adapter import DatasetAdapter
from trajbench.data.batch import SceneDataset, make_loader
from trajbench.engine.data import prepare_split
from trajbench.evaluation.ground_truth import load_ground_truth
from trajbench.evaluation.results import EvalMetrics
from trajbench.evaluation.scoring import score_store
from trajbench.evaluation.store import PredictionStore, Provenance
from trajbench.forecast import Predictor, forecast_to_city
from trajbench.precision import autocast, upcast

PROTOCOLS = {"av1": ("av1",), "av2": ("av2", "av2_multi")}


@dataclass(frozen=True)
class EvalResult:
    """Where an evaluation wrote its outputs, and its metrics (None without ground truth)."""

    store_path: Path
    metrics_path: Path | None
    metrics: EvalMetrics | None


def predict_store(
    model: Predictor,
    dataset: SceneDataset,
    provenance: Provenance,
    batch_size: int = 16,
    device: str | torch.device = "cpu",
    only: str = "all",
    progress: bool = True,
    precision: str = "fp32",
) -> PredictionStore:
    """Predictions of `model` for every scene of `dataset` (no augmentation), city frame, with
    the forward passes in `precision`."""
    model.eval().to(device)
    parts = []
    loader = make_loader(dataset, batch_size)
    with torch.no_grad():
        for batch in tqdm(loader, desc=f"predict {provenance.predictor}", disable=not progress,
                          unit="batch"):
            batch = batch.to(device)
            with autocast(precision, device):
                forecast = model(batch)
            if precision != "fp32":
                forecast = upcast(forecast)
            city = forecast_to_city(forecast, batch).cpu().numpy()
            parts.append(PredictionStore.from_batch(
                city, forecast.probs.detach().double().cpu().numpy(),
                batch["agents", "mask"].cpu().numpy(), batch["agents", "category"].cpu().numpy(),
                batch["meta"], provenance, only=only,
            ))
    if not parts:
        raise ValueError(f"no scenes to predict in {dataset.cache.path}")
    return PredictionStore.concat(parts)


def evaluate_model(
    model: Predictor,
    provenance: Provenance,
    adapter: DatasetAdapter,
    root: str | Path,
    out_dir: str | Path,
    cache_root: str | Path,
    limit: int | None = None,
    batch_size: int = 16,
    device: str | torch.device = "cpu",
    progress: bool = True,
    precision: str = "fp32",
) -> EvalResult:
    """Predict `provenance.split` under `root` with `adapter`, write the store, score it.

    Metrics follow the data's protocol: AV1 (focal agent, K = 6 and 1, renormalised), AV2
    single-agent (focal, probabilities as given) plus AV2 multi-world (scored tracks). Scenarios
    that preprocessing skipped are listed in the metrics (``skipped_scenarios``)."""
    start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prepared = prepare_split(adapter, provenance.dataset, root, provenance.split, cache_root,
                             limit=limit, layout=getattr(model, "layout", None),
                             progress=progress)
    store = predict_store(model, SceneDataset(prepared.cache_dir), provenance, batch_size,
                          device, progress=progress, precision=precision)
    store_path = store.write(out / "predictions.parquet")
    try:
        truth, failures = load_ground_truth(adapter, Path(root), provenance.split,
                                            scenario_ids=list(store.scenarios()),
                                            progress=progress)
    except ValueError as exc:  # e.g. a test split: no futures to score against
        print(f"no metrics for {provenance.split}: {exc}")
        return EvalResult(store_path, None, None)
    scores = {protocol: score_store(store, truth, protocol=protocol)
              for protocol in PROTOCOLS[prepared.layout]}
    metrics = EvalMetrics(
        provenance=provenance.to_dict(), protocol=PROTOCOLS[prepared.layout][0], scores=scores,
        num_scenarios=len(store.scenarios()), ground_truth_failures=failures,
        skipped_scenarios=list(prepared.report.failures),
        seconds=time.perf_counter() - start)
    metrics_path = metrics.write(out / "metrics.json")
    return EvalResult(store_path, metrics_path, metrics)
