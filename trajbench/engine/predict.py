"""Prediction: a predictor over a split → a prediction store (city frame) and its metrics.

`predicted_parts` runs a model over a feature cache in batches, in ascending scenario order,
and yields each batch's K trajectories per kept track (converted once by
`trajbench.forecast.forecast_to_city`) as a `PredictionStore` with provenance; `predict_store`
concatenates them in memory, `predict_to_file` writes them to a store file as they come.
`evaluate_model` adds the data preparation (preprocess the split into the shared cache) and the
scoring (`trajbench.evaluation.scoring`) against ground truth read by the dataset adapter
(`trajbench.evaluation.ground_truth`), chunk by chunk, and writes ``OUT/predictions.parquet``
and ``OUT/metrics.json`` atomically; its memory does not grow with the split. A split without
futures (a test split) gets a store and no metrics. ``precision`` (concrete: ``fp32`` /
``bf16``) is that of the forward passes (`trajbench.precision.autocast`); the outputs are
converted to fp32 / fp64 before they are stored.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm import tqdm

from trajbench.adapter import DatasetAdapter
from trajbench.config_fields import first_line
from trajbench.data.batch import SceneDataset, collate_scenes
from trajbench.engine.data import default_workers, loader, prepare_split, to_device
from trajbench.evaluation.ground_truth import ground_truth_chunks
from trajbench.evaluation.results import EvalMetrics
from trajbench.evaluation.scoring import merge_scores, score_store
from trajbench.evaluation.store import DEFAULT_COORDINATES, PredictionStore, Provenance
from trajbench.evaluation.store_files import CHUNK_SCENARIOS, StoreReader, StoreWriter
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


def scenario_order(dataset: SceneDataset) -> list[int]:
    """Indices of `dataset` in ascending scenario-id order (the store's order; an AV1 split is
    listed by integer sequence id, which is not the string order)."""
    ids = [str(dataset.meta(i)["scenario_id"]) for i in range(len(dataset))]
    return sorted(range(len(ids)), key=ids.__getitem__)


def predicted_parts(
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
) -> Iterator[PredictionStore]:
    """The predictions of `model` for every scene of `dataset`, one `PredictionStore` per batch,
    in ascending scenario order (no augmentation), city frame, with the forward passes in
    `precision` on `device` (`num_workers` loader processes; None: the device's default,
    `trajbench.engine.data.default_workers`). `only`: the tracks kept (`PredictionStore
    .from_batch`: ``"all"``, ``"scored"`` = FOCAL and SCORED, or ``"focal"``).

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
    order = scenario_order(dataset)
    batches = [order[i:i + batch_size] for i in range(0, len(order), batch_size)]
    failed: list[dict[str, str]] = []
    produced = 0

    def predict(host: TensorDict) -> PredictionStore:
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
        return PredictionStore.from_batch(
            both[..., :-1].reshape(city.shape), both[..., -1],
            host["agents", "mask"].numpy(), host["agents", "category"].numpy(),
            host["meta"], provenance, only=only,
        )

    with torch.no_grad():
        for rows, host in tqdm(zip(batches, loader(dataset, batches, with_rpe, workers, device),
                                   strict=True),
                               total=len(batches), desc=f"predict {provenance.predictor}",
                               disable=not progress, unit="batch"):
            try:
                part = predict(host)
            except (MemoryError, torch.cuda.OutOfMemoryError, ForecastShapeError):
                raise  # not one scene's fault
            except Exception:  # noqa: BLE001 - a plugin failing on one scene of a batch
                for row in rows:
                    single = collate_scenes([dataset[row]], with_rpe=with_rpe)
                    try:
                        one = predict(single)
                    except (MemoryError, torch.cuda.OutOfMemoryError, ForecastShapeError):
                        raise
                    except Exception as exc:  # noqa: BLE001
                        meta = single["meta"][0]
                        first = first_line(exc)
                        reason = (f"predictor {provenance.predictor!r} raised "
                                  f"{type(exc).__name__}: {first}")
                        failed.append({"source": str(meta.get("source") or meta["scenario_id"]),
                                       "reason": reason})
                        if skipped is not None:
                            skipped.append(failed[-1])
                        print(f"skipped scenario {meta['scenario_id']}: {reason}")
                        continue
                    produced += 1
                    yield one
                continue
            produced += 1
            yield part
    if not produced:
        why = f" (every scene failed; first: {failed[0]['reason']})" if failed else ""
        raise ValueError(f"no scenes to predict in {dataset.cache.path}{why}")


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
    """`predicted_parts` as one store in memory (small splits, tests, tables); `predict_to_file`
    writes a split of any size in bounded memory."""
    return PredictionStore.concat(list(predicted_parts(
        model, dataset, provenance, batch_size, device, only, progress, precision, num_workers,
        skipped)))


def predict_to_file(
    model: Predictor,
    dataset: SceneDataset,
    provenance: Provenance,
    path: str | Path,
    batch_size: int = 16,
    device: str | torch.device = "cpu",
    only: str = "scored",
    progress: bool = True,
    precision: str = "fp32",
    num_workers: int | None = 0,
    skipped: list[dict[str, str]] | None = None,
    coordinates: str = DEFAULT_COORDINATES,
) -> StoreWriter:
    """`predicted_parts` written to the store file `path` as they come (row groups of whole
    scenarios, `trajbench.evaluation.store_files`), so memory does not grow with the split; the
    file appears (atomically) only when every batch is done. Returns the closed writer
    (``rows_written``, ``scenarios_written``)."""
    writer: StoreWriter | None = None
    try:
        for part in predicted_parts(model, dataset, provenance, batch_size, device, only,
                                    progress, precision, num_workers, skipped):
            if writer is None:
                writer = StoreWriter(path, provenance, part.num_modes, part.num_steps,
                                     coordinates)
            writer.append(part)
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    assert writer is not None  # predicted_parts raises when nothing was predicted
    writer.close()
    return writer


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
    tracks: str = "scored",
    coordinates: str = DEFAULT_COORDINATES,
) -> EvalResult:
    """Predict `provenance.split` under `root` with `adapter`, write the store, score it.

    Metrics follow the data's protocol: AV1 (focal agent, K = 6 and 1, renormalised), AV2
    single-agent (focal, probabilities as given) plus AV2 multi-world (scored tracks). Scenarios
    that preprocessing skipped are listed in the metrics (``skipped_scenarios``).

    Memory is bounded by a batch and a scoring chunk, not by the split: the store is written as
    it is predicted (`predict_to_file`; `tracks` kept, coordinates in `coordinates`), then read
    back `CHUNK_SCENARIOS` scenarios at a time beside the same scenarios' ground truth, and the
    chunks' scores are merged exactly (`merge_scores`). The metrics are those of the stored
    values (what ``trajbench score`` and a submission made from the store see)."""
    start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prepared = prepare_split(adapter, provenance.dataset, root, provenance.split, cache_root,
                             limit=limit, layout=getattr(model, "layout", None),
                             progress=progress, reuse_full_cache=True)
    failed: list[dict[str, str]] = []
    writer = predict_to_file(model, prepared.dataset(), provenance,
                             out / "predictions.parquet", batch_size, device, only=tracks,
                             progress=progress, precision=precision, num_workers=num_workers,
                             skipped=failed, coordinates=coordinates)
    store_path = writer.path
    reader = StoreReader(store_path)
    protocols = PROTOCOLS[prepared.layout]
    current: list[PredictionStore] = []

    def chunk_ids() -> Iterator[np.ndarray]:
        for part in reader.chunks(CHUNK_SCENARIOS):
            current[:] = [part]
            yield part.scenarios()

    truths = ground_truth_chunks(adapter, Path(root), provenance.split, chunk_ids(),
                                 progress=progress, total=writer.scenarios_written,
                                 desc=f"score {provenance.split}")
    parts: dict[str, list[dict]] = {protocol: [] for protocol in protocols}
    failures: list[dict[str, str]] = []
    while True:
        try:
            truth, failed_gt = next(truths)
        except StopIteration:
            break
        except ValueError as exc:  # e.g. a test split: no futures to score against
            print(f"no metrics for {provenance.split}: {exc}")
            return EvalResult(store_path, None, None)
        failures += failed_gt
        for protocol in protocols:
            parts[protocol].append(score_store(current[0], truth, protocol=protocol))
    scores = {protocol: merge_scores(parts[protocol]) for protocol in protocols}
    metrics = EvalMetrics(
        provenance=provenance.to_dict(), protocol=protocols[0], scores=scores,
        num_scenarios=writer.scenarios_written, ground_truth_failures=failures,
        skipped_scenarios=list(prepared.report.failures) + failed,
        seconds=time.perf_counter() - start)
    metrics_path = metrics.write(out / "metrics.json")
    return EvalResult(store_path, metrics_path, metrics)
