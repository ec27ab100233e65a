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
from tensordict import TensorDict
from tqdm import tqdm

from trajbench.adapter import DatasetAdapter
from trajbench.data.batch import SceneDataset, collate_scenes
from trajbench.engine.data import default_workers, loader, prepare_split, to_device
from trajbench.evaluation.ground_truth import load_ground_truth
from trajbench.evaluation.results import EvalMetrics
from trajbench.evaluation.scoring import score_store
from trajbench.evaluation.store import PredictionStore, Provenance
from trajbench.forecast import Forecast, Predictor, forecast_to_city
from trajbench.precision import autocast, upcast

PROTOCOLS = {"av1": ("av1",), "av2": ("av2", "av2_multi")}


@dataclass(frozen=True)
class EvalResult:
    """Where an evaluation wrote its outputs, and its metrics (None without ground truth)."""

    store_path: Path
    metrics_path: Path | None
    metrics: EvalMetrics | None


class ForecastShapeError(ValueError):
    """A predictor's forecast does not fit its batch (`check_forecast_shape`)."""


def check_forecast_shape(forecast: Forecast, batch: TensorDict, predictor: str) -> None:
    """Refuse, in one line, a forecast that does not fit its batch: ``trajs [B, A, K, T, 2]``
    with the batch's B and A and the data's horizon T, ``probs [B, A, K]`` (a plugin's wrong K
    or T would otherwise be found only when scoring, after the store was written)."""
    trajs, probs = tuple(forecast.trajs.shape), tuple(forecast.probs.shape)
    b, a = tuple(batch["agents", "mask"].shape)
    future = batch["agents"].get("future", None)
    horizon = None if future is None or future.shape[2] == 0 else future.shape[2]  # 0: test
    expected = f"[{b}, {a}, K, {horizon if horizon is not None else 'T'}, 2]"
    if (len(trajs) != 5 or trajs[:2] != (b, a) or trajs[-1] != 2 or trajs[2] < 1
            or (horizon is not None and trajs[3] != horizon) or probs != trajs[:3]):
        raise ForecastShapeError(f"predictor {predictor!r} returned trajs {list(trajs)} and probs "
                         f"{list(probs)}; this batch needs trajs {expected} and probs "
                         f"[{b}, {a}, K]")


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
    skipped: list[dict[str, str]] | None = None,
) -> PredictionStore:
    """Predictions of `model` for every scene of `dataset` (no augmentation), city frame, with
    the forward passes in `precision` on `device` (`num_workers` loader processes; None: the
    device's default, `trajbench.engine.data.default_workers`).

    A batch whose forward raises (a plugin failing on one scene) is predicted again scene by
    scene; a scene that raises alone is left out, printed in one line and appended to
    `skipped` (``{"source", "reason"}``), and the others are kept. A forecast of the wrong
    shape is an error (`check_forecast_shape`); so is running out of memory, or every scene
    failing.

    Per batch one host sync besides the model's own: the city-frame trajectories and the
    probabilities come back in one copy; masks, categories and metadata are read from the
    batch as the loader made it, on the host."""
    device = torch.device(device)
    model.eval().to(device)
    workers = default_workers(device) if num_workers is None else num_workers
    with_rpe = "rpe" in getattr(model, "consumes", ("rpe",))
    batches = [list(range(i, min(i + batch_size, len(dataset))))
               for i in range(0, len(dataset), batch_size)]
    parts: list[PredictionStore] = []
    failed: list[dict[str, str]] = []

    def predict(host: TensorDict) -> None:
        batch = to_device(host, device)
        with autocast(precision, device):
            forecast = model(batch)
        if precision != "fp32":
            forecast = upcast(forecast)
        check_forecast_shape(forecast, host, provenance.predictor)
        city = forecast_to_city(forecast, batch).double()  # [B, A, K, T, 2]
        b, a, k = city.shape[:3]
        both = torch.cat([city.reshape(b, a, k, -1), forecast.probs.detach().double()
                          .reshape(b, a, k, 1)], dim=-1).cpu().numpy()  # the one copy
        parts.append(PredictionStore.from_batch(
            both[..., :-1].reshape(city.shape), both[..., -1],
            host["agents", "mask"].numpy(), host["agents", "category"].numpy(),
            host["meta"], provenance, only=only,
        ))

    with torch.no_grad():
        for rows, host in tqdm(zip(batches, loader(dataset, batches, with_rpe, workers, device),
                                   strict=True),
                               total=len(batches), desc=f"predict {provenance.predictor}",
                               disable=not progress, unit="batch"):
            try:
                predict(host)
            except (MemoryError, torch.cuda.OutOfMemoryError, ForecastShapeError):
                raise  # not one scene's fault
            except Exception:  # noqa: BLE001 - a plugin failing on one scene of a batch
                for row in rows:
                    single = collate_scenes([dataset[row]], with_rpe=with_rpe)
                    try:
                        predict(single)
                    except (MemoryError, torch.cuda.OutOfMemoryError, ForecastShapeError):
                        raise
                    except Exception as exc:  # noqa: BLE001
                        meta = single["meta"][0]
                        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                        reason = (f"predictor {provenance.predictor!r} raised "
                                  f"{type(exc).__name__}: {first}")
                        failed.append({"source": str(meta.get("source") or meta["scenario_id"]),
                                       "reason": reason})
                        print(f"skipped scenario {meta['scenario_id']}: {reason}")
    if skipped is not None:
        skipped.extend(failed)
    if not parts:
        why = f" (every scene failed; first: {failed[0]['reason']})" if failed else ""
        raise ValueError(f"no scenes to predict in {dataset.cache.path}{why}")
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
    failed: list[dict[str, str]] = []
    store = predict_store(model, SceneDataset(prepared.cache_dir), provenance, batch_size,
                          device, progress=progress, precision=precision,
                          num_workers=num_workers, skipped=failed)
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
        skipped_scenarios=list(prepared.report.failures) + failed,
        seconds=time.perf_counter() - start)
    metrics_path = metrics.write(out / "metrics.json")
    return EvalResult(store_path, metrics_path, metrics)
