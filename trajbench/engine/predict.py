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
from trajbench.data.batch import SceneDataset
from trajbench.engine.data import default_workers, loader, prepare_split, to_device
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
    num_workers: int | None = 0,
) -> PredictionStore:
    """Predictions of `model` for every scene of `dataset` (no augmentation), city frame, with
    the forward passes in `precision` on `device` (`num_workers` loader processes; None: the
    device's default, `trajbench.engine.data.default_workers`).

    Per batch one host sync besides the model's own: the city-frame trajectories and the
    probabilities come back in one copy; masks, categories and metadata are read from the
    batch as the loader made it, on the host."""
    device = torch.device(device)
    model.eval().to(device)
    workers = default_workers(device) if num_workers is None else num_workers
    with_rpe = "rpe" in getattr(model, "consumes", ("rpe",))
    batches = [list(range(i, min(i + batch_size, len(dataset))))
               for i in range(0, len(dataset), batch_size)]
    parts = []
    with torch.no_grad():
        for host in tqdm(loader(dataset, batches, with_rpe, workers, device),
                         total=len(batches), desc=f"predict {provenance.predictor}",
                         disable=not progress, unit="batch"):
            batch = to_device(host, device)
            with autocast(precision, device):
                forecast = model(batch)
            if precision != "fp32":
                forecast = upcast(forecast)
            city = forecast_to_city(forecast, batch).double()  # [B, A, K, T, 2]
            b, a, k = city.shape[:3]
            both = torch.cat([city.reshape(b, a, k, -1), forecast.probs.detach().double()
                              .reshape(b, a, k, 1)], dim=-1).cpu().numpy()  # the one copy
            parts.append(PredictionStore.from_batch(
                both[..., :-1].reshape(city.shape), both[..., -1],
                host["agents", "mask"].numpy(), host["agents", "category"].numpy(),
                host["meta"], provenance, only=only,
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
    num_workers: int | None = None,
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
                          device, progress=progress, precision=precision,
                          num_workers=num_workers)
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
