"""Ground truth from a dataset adapter, scores of a prediction store, and ensembles of stores.

* `load_ground_truth` reads the future (the steps after the observed window) of the focal /
  scored / all tracks of a split with its `DatasetAdapter`, in the **city frame**, as a
  `GroundTruth` (rows in the prediction store's canonical order: scenarios ascending, tracks in
  the scene's order). Scenarios that fail to load are listed (file + reason) and skipped.
* `score_store` scores a `PredictionStore` against a `GroundTruth` with the metric core
  (`trajbench.metrics`), never re-implementing a metric:

  - ``"av1"``: the AV1 evaluator: focal track, top-K by probability **renormalised**, minADE of
    the min-FDE mode, miss at 2 m (`displacement_metrics(..., renormalize=True)`);
  - ``"av2"``: AV2 single-agent: the same reduction with the probabilities **as given**
    (`renormalize=False`, av2's ``compute_brier_fde`` default);
  - ``"av2_multi"``: AV2 multi-world (`world_metrics`) over the scored tracks (FOCAL and
    SCORED). World k is mode k of every scored track; **the world probabilities are the focal
    row's probabilities** (the store keeps per-track probabilities; a joint predictor writes the
    same vector on every row). With a budget ``k`` smaller than the store's K the ``k`` most
    probable worlds are kept (stable ties), probabilities not renormalised.

  Means are exact (`MetricAccumulator`); every metric name carries the budget suffix
  (``min_fde_k6``). The single-agent protocols score the focal track by default
  (``agents="scored"`` / ``"all"`` score more tracks, with a per-category breakdown).
* `ensemble_stores` K-means-ensembles stores of the same split (`trajbench.ensemble`).
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from trajbench.adapter import DatasetAdapter, DatasetConfigError
from trajbench.ensemble import kmeans_ensemble, kmeans_ensemble_worlds
from trajbench.metrics import (
    MISS_THRESHOLD,
    MetricAccumulator,
    bin_labels,
    constant_velocity_error,
    difficulty_bins,
    displacement_metrics,
    track_category_labels,
    world_metrics,
)
from trajbench.metrics.errors import last_valid_index
from trajbench.predictions import (
    PredictionStore,
    Provenance,
    canonical_order,
    match_pairs,
    pair_codes,
    row_keys,
)
from trajbench.scene import Scene, SceneError, TrackCategory

PROTOCOLS = ("av1", "av2", "av2_multi")
TRACKS = ("focal", "scored", "all")
GROUPS = ("category", "object_type", "city", "difficulty")
#: default difficulty-bin edges (m) of the model-free constant-velocity FDE
DIFFICULTY_EDGES = (1.0, 2.0, 4.0, 8.0)
#: per-scenario world metrics that are averaged over scenarios
WORLD_KEYS = ("avg_min_ade", "avg_min_fde", "actor_mr", "avg_brier_min_fde",
              "actor_collision_rate")
#: scenarios per chunk of multi-world scoring and ensembling (bounds the padded [S, A, ...])
WORLD_CHUNK = 1024
#: tracks per chunk of the per-track ensemble (bounds the pooled [R, M*K, T, 2] copy)
ENSEMBLE_CHUNK_ROWS = 1 << 16


# --- ground truth ----------------------------------------------------------------------------


@dataclass(eq=False)
class GroundTruth:
    """Observed history and future of the evaluated tracks, city frame, one row per track.

    ``scenario_ids [R]``, ``track_ids [R]`` (str), ``categories [R]`` int8 `TrackCategory`,
    ``object_types [R]`` (str), ``future [R, T, 2]`` float64 and ``valid [R, T]`` bool (the steps
    after the observed window), ``history [R, H, 2]`` float64 and ``history_valid [R, H]`` (the
    observed window), ``cities`` scenario id -> city. Rows: scenarios ascending, tracks in the
    scene's order (the prediction store's canonical order).
    """

    scenario_ids: np.ndarray
    track_ids: np.ndarray
    categories: np.ndarray
    object_types: np.ndarray
    future: np.ndarray
    valid: np.ndarray
    history: np.ndarray
    history_valid: np.ndarray
    cities: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        r = len(self.scenario_ids)
        if self.future.ndim != 3 or self.future.shape[0] != r or self.future.shape[-1] != 2:
            raise ValueError(f"future must be [R={r}, T, 2], got {self.future.shape}")
        if self.valid.shape != self.future.shape[:2] or self.valid.dtype != bool:
            raise ValueError(f"valid must be bool [R, T] = {self.future.shape[:2]}")
        if self.history.shape[0] != r or self.history_valid.shape != self.history.shape[:2]:
            raise ValueError("history / history_valid must be [R, H, 2] / [R, H]")
        for name in ("track_ids", "categories", "object_types"):
            if getattr(self, name).shape != (r,):
                raise ValueError(f"{name} must be [R] = ({r},)")
        if len(np.unique(pair_codes(self.pairs())[0])) != r:
            raise ValueError("duplicate (scenario, track) pairs in the ground truth")
        missing = set(np.unique(self.scenario_ids).tolist()) - set(self.cities)
        if missing:
            raise ValueError(f"no city for scenario(s) {sorted(missing)[:3]}")

    def __len__(self) -> int:
        return len(self.scenario_ids)

    @property
    def num_steps(self) -> int:
        return self.future.shape[1]

    def pairs(self) -> tuple[np.ndarray, np.ndarray]:
        return self.scenario_ids, self.track_ids

    def keys(self) -> np.ndarray:
        """``[R]`` string keys of the (scenario, track) pairs."""
        return row_keys(self.scenario_ids, self.track_ids)

    def scenarios(self) -> np.ndarray:
        """Sorted unique scenario ids."""
        return np.unique(self.scenario_ids)

    @property
    def observed_last(self) -> np.ndarray:
        """``[R, 2]`` last valid observed position (city frame); NaN without one."""
        idx, has = last_valid_index(torch.from_numpy(self.history_valid))
        last = self.history[np.arange(len(self)), idx.numpy()]
        return np.where(has.numpy()[:, None], last, np.nan)

    def take(self, rows: np.ndarray) -> GroundTruth:
        sids = self.scenario_ids[rows]
        cities = {s: self.cities[s] for s in np.unique(sids).tolist()}
        return GroundTruth(sids, self.track_ids[rows], self.categories[rows],
                           self.object_types[rows], self.future[rows], self.valid[rows],
                           self.history[rows], self.history_valid[rows], cities)

    def select(self, tracks: str = "scored") -> GroundTruth:
        """The ``"focal"``, ``"scored"`` (FOCAL and SCORED) or ``"all"`` rows."""
        return self.take(_category_mask(self.categories, tracks))

    @staticmethod
    def concat(parts: Sequence[GroundTruth]) -> GroundTruth:
        """Rows of several ground truths, in canonical order."""
        if not parts:
            raise ValueError("concat needs at least one GroundTruth")
        cat = {name: np.concatenate([getattr(p, name) for p in parts])
               for name in ("scenario_ids", "track_ids", "categories", "object_types", "future",
                            "valid", "history", "history_valid")}
        order = canonical_order(cat["scenario_ids"])
        cities: dict[str, str] = {}
        for p in parts:
            cities.update(p.cities)
        return GroundTruth(**{k: v[order] for k, v in cat.items()}, cities=cities)


def _category_mask(categories: np.ndarray, tracks: str) -> np.ndarray:
    if tracks not in TRACKS:
        raise ValueError(f"tracks must be one of {TRACKS}, got {tracks!r}")
    if tracks == "focal":
        return categories == TrackCategory.FOCAL
    if tracks == "scored":
        return categories >= TrackCategory.SCORED
    return np.ones(len(categories), dtype=bool)


def scene_ground_truth(scene: Scene, tracks: str = "scored") -> GroundTruth:
    """The `GroundTruth` rows of one scene (city frame). Raises if it has no future steps."""
    meta = scene.meta
    if meta.future_steps == 0:
        raise ValueError(f"{meta.source or meta.scenario_id}: scenario {meta.scenario_id} of "
                         f"split {meta.split!r} has no future steps (a test split?); ground truth "
                         f"needs a split with futures (train / val)")
    t = scene.tracks
    sel = np.flatnonzero(_category_mask(t.categories, tracks))
    obs = meta.observed_steps
    n = len(sel)
    return GroundTruth(
        scenario_ids=np.full(n, meta.scenario_id).astype(str),
        track_ids=np.array([t.ids[i] for i in sel], dtype=str).reshape(n),
        categories=t.categories[sel].astype(np.int8),
        object_types=np.array([str(t.object_types[i]) for i in sel], dtype=str).reshape(n),
        future=t.positions[sel, obs:].astype(np.float64),
        valid=t.valid[sel, obs:].astype(bool),
        history=t.positions[sel, :obs].astype(np.float64),
        history_valid=t.valid[sel, :obs].astype(bool),
        cities={meta.scenario_id: meta.city},
    )


def _empty_ground_truth(future_steps: int, observed_steps: int) -> GroundTruth:
    return GroundTruth(np.zeros(0, str), np.zeros(0, str), np.zeros(0, np.int8),
                       np.zeros(0, str), np.zeros((0, future_steps, 2)),
                       np.zeros((0, future_steps), bool), np.zeros((0, observed_steps, 2)),
                       np.zeros((0, observed_steps), bool))


def _path_tokens(path: Path) -> set[str]:
    return set(re.split(r"[^0-9A-Za-z-]+", str(path))) | {path.stem}


def _load_scenes(adapter: DatasetAdapter, files: Sequence[Path], split: str, tracks: str,
                 wanted: set[str] | None, progress: bool, parts: list[GroundTruth],
                 failures: list[dict[str, str]], seen: set[str]) -> None:
    """Load `files`, appending their ground truth to `parts` and their failures to `failures`."""
    for path in tqdm(files, disable=not progress, unit="scene", desc=f"ground truth {split}"):
        try:
            scene = adapter.load(Path(path), split)
        except DatasetConfigError:
            raise  # the set-up (e.g. a map folder), not one scenario, is broken
        except SceneError as exc:
            failures.append({"source": exc.source, "reason": exc.reason})
            continue
        except Exception as exc:  # one bad scenario never kills the run
            failures.append({"source": str(path),
                             "reason": f"unexpected {type(exc).__name__}: {exc}"})
            continue
        sid = scene.meta.scenario_id
        if wanted is not None and sid not in wanted:
            continue
        seen.add(sid)
        parts.append(scene_ground_truth(scene, tracks))


def load_ground_truth(
    adapter: DatasetAdapter,
    root: str | Path,
    split: str,
    scenario_ids: Iterable[str] | None = None,
    tracks: str = "scored",
    progress: bool = True,
) -> tuple[GroundTruth, list[dict[str, str]]]:
    """The ground truth (city frame) of `split` under `root`, and the scenarios that failed.

    Args:
        adapter: the dataset adapter that reads `root`.
        scenario_ids: only these scenarios (default: all). Files whose path names an id are
            read first; the others only if some ids are still missing afterwards.
        tracks: ``"focal"``, ``"scored"`` (FOCAL and SCORED) or ``"all"``.

    Returns:
        ``(GroundTruth, failures)`` with failures ``[{"source": file, "reason": ...}]``.
        Raises ``ValueError`` on a scenario without future steps (a test split).
    """
    if tracks not in TRACKS:
        raise ValueError(f"tracks must be one of {TRACKS}, got {tracks!r}")
    files = list(adapter.scenario_files(Path(root), split))
    wanted = None if scenario_ids is None else {str(s) for s in scenario_ids}
    parts: list[GroundTruth] = []
    failures: list[dict[str, str]] = []
    seen: set[str] = set()
    if wanted is None:
        _load_scenes(adapter, files, split, tracks, None, progress, parts, failures, seen)
    else:
        named = [f for f in files if _path_tokens(Path(f)) & wanted]
        _load_scenes(adapter, named, split, tracks, wanted, progress, parts, failures, seen)
        if wanted - seen:
            rest = [f for f in files if not _path_tokens(Path(f)) & wanted]
            _load_scenes(adapter, rest, split, tracks, wanted - seen, progress, parts, failures,
                         seen)
    if not parts:
        return _empty_ground_truth(adapter.future_steps, adapter.observed_steps), failures
    steps = {p.num_steps for p in parts}
    if len(steps) > 1:
        raise ValueError(f"{root}/{split}: scenarios have different future lengths {steps}")
    return GroundTruth.concat(parts), failures


# --- scoring ---------------------------------------------------------------------------------


def _budgets(k: int | Sequence[int]) -> list[int]:
    ks = [k] if isinstance(k, int) else [int(v) for v in k]
    if not ks or min(ks) < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    return ks


def _match(store: PredictionStore, gt: GroundTruth, rows: np.ndarray, allow_missing: bool,
           what: str) -> np.ndarray:
    """Store row of every ground-truth row in `rows` (-1 where the store has none)."""
    idx = match_pairs(store.pairs(), (gt.scenario_ids[rows], gt.track_ids[rows]))
    missing = idx < 0
    if missing.any() and not allow_missing:
        first = rows[np.flatnonzero(missing)[0]]
        raise ValueError(
            f"{int(missing.sum())} track(s) to score ({what}) have no prediction "
            f"(e.g. scenario {gt.scenario_ids[first]}, track {gt.track_ids[first]}); pass "
            f"allow_missing=True to score the rest")
    return idx


def _missing_report(store: PredictionStore, gt: GroundTruth, rows: np.ndarray,
                    idx: np.ndarray, dropped: np.ndarray) -> dict[str, Any]:
    gt_scen = np.unique(gt.scenario_ids[rows])
    return {
        "scenarios": sorted(np.unique(gt.scenario_ids[rows[idx < 0]]).tolist()),
        "tracks": int((idx < 0).sum()),
        "scenarios_dropped": sorted(np.unique(dropped).tolist()),
        "not_in_ground_truth": sorted(np.setdiff1d(store.scenarios(), gt_scen).tolist()),
    }


def _labels(gt: GroundTruth, rows: np.ndarray, groups: Sequence[str],
            edges: Sequence[float]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Group labels ``{name: [N]}`` of the ground-truth rows and their CV-FDE difficulty ``[N]``."""
    cv = constant_velocity_error(
        torch.from_numpy(gt.history[rows]), torch.from_numpy(gt.future[rows]),
        history_valid=torch.from_numpy(gt.history_valid[rows]),
        valid=torch.from_numpy(gt.valid[rows]))
    out: dict[str, np.ndarray] = {}
    for name in groups:
        if name == "category":
            out[name] = track_category_labels(gt.categories[rows])
        elif name == "object_type":
            out[name] = gt.object_types[rows]
        elif name == "city":
            uniq, inv = np.unique(gt.scenario_ids[rows], return_inverse=True)
            out[name] = np.array([gt.cities[s] for s in uniq.tolist()], dtype=str)[inv]
        elif name == "difficulty":
            bins, e = difficulty_bins(cv, edges=list(edges))
            out[name] = bin_labels(bins, e)
        else:
            raise ValueError(f"unknown group {name!r}; expected some of {GROUPS}")
    return out, cv.numpy()


def _floats(values: torch.Tensor | np.ndarray) -> list[float]:
    arr = values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else values
    return [float(v) for v in np.asarray(arr, dtype=np.float64).reshape(-1)]


def score_store(
    store: PredictionStore,
    gt: GroundTruth,
    protocol: str = "av1",
    k: int | Sequence[int] = (6, 1),
    groups: Sequence[str] = ("city", "difficulty"),
    *,
    agents: str = "focal",
    allow_missing: bool = False,
    miss_threshold: float = MISS_THRESHOLD,
    difficulty_edges: Sequence[float] = DIFFICULTY_EDGES,
) -> dict[str, Any]:
    """Score `store` against `gt` under `protocol` (module docstring); a JSON-able dict.

    Args:
        k: mode (world) budgets; every metric name gets the suffix ``_k{k}``.
        groups: breakdowns, some of `GROUPS` (``difficulty`` = bins of the model-free
            constant-velocity FDE, `trajbench.metrics.constant_velocity_error`, with
            `difficulty_edges`; for ``av2_multi`` the labels are the focal track's).
        agents: single-agent protocols only: the ground-truth tracks scored (``"focal"``,
            ``"scored"``, ``"all"``); `gt` must hold them.
        allow_missing: score what has predictions instead of raising on a track without one
            (``av2_multi`` then drops the scenarios with a missing scored track).

    Returns:
        ``{"protocol", "num_scenarios", "num_tracks", "k", "conventions", "metrics" (overall
        means, with ``n``), "breakdowns" ({group: {label: means}}), "omitted" (NaN counts),
        "missing" ({"scenarios", "tracks", "scenarios_dropped", "not_in_ground_truth"}),
        "per_scenario" ({"scenario_ids": [...], metric: [...]} of the focal track, or of the
        worlds for av2_multi, plus ``cv_fde``), "provenance", "accumulator" (state_dict)}``.
        Float values may be NaN / inf (Python's json writes and reads them).
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    ks = _budgets(k)
    if store.num_steps != gt.num_steps:
        raise ValueError(f"the store predicts {store.num_steps} steps, the ground truth has "
                         f"{gt.num_steps}")
    if max(ks) > store.num_modes:
        raise ValueError(f"budget k = {max(ks)} exceeds the store's {store.num_modes} modes")
    if protocol == "av2_multi":
        result = _score_worlds(store, gt, ks, groups, allow_missing, miss_threshold,
                               difficulty_edges)
    else:
        result = _score_single(store, gt, protocol, ks, groups, agents, allow_missing,
                               miss_threshold, difficulty_edges)
    result["provenance"] = store.provenance.to_dict()
    return result


def _score_single(store, gt, protocol, ks, groups, agents, allow_missing, miss_threshold,
                  edges) -> dict[str, Any]:
    all_rows = np.flatnonzero(_category_mask(gt.categories, agents))
    all_idx = _match(store, gt, all_rows, allow_missing, agents)
    ok = all_idx >= 0
    rows, idx = all_rows[ok], all_idx[ok]
    dropped = np.setdiff1d(gt.scenario_ids[all_rows], gt.scenario_ids[rows])
    acc = MetricAccumulator()
    labels, cv = _labels(gt, rows, groups, edges)
    metrics: dict[str, torch.Tensor] = {}
    if len(rows):
        metrics = displacement_metrics(
            torch.from_numpy(store.trajs[idx]), torch.from_numpy(gt.future[rows]),
            torch.from_numpy(store.probs[idx]), k=ks, valid=torch.from_numpy(gt.valid[rows]),
            miss_threshold=miss_threshold, renormalize=protocol == "av1")
        acc.update(metrics, groups=labels)
    focal = gt.categories[rows] == TrackCategory.FOCAL
    per_scenario: dict[str, list] = {"scenario_ids": gt.scenario_ids[rows[focal]].tolist()}
    per_scenario.update({name: _floats(v.numpy()[focal]) for name, v in metrics.items()})
    per_scenario["cv_fde"] = _floats(cv[focal])
    missing = _missing_report(store, gt, all_rows, all_idx, dropped)
    conventions = {"tracks": agents, "renormalize": protocol == "av1",
                   "miss_threshold": miss_threshold, "best_mode": "min FDE among the top-k"}
    return _result(protocol, ks, acc, len(np.unique(gt.scenario_ids[rows])), len(rows),
                   conventions, missing, per_scenario)


def _result(protocol, ks, acc, num_scenarios, num_tracks, conventions, missing, per_scenario,
            extra_metrics: Mapping[str, float] | None = None) -> dict[str, Any]:
    computed = acc.compute()
    overall = dict(computed["overall"])
    overall.update(extra_metrics or {})
    return {
        "protocol": protocol,
        "num_scenarios": int(num_scenarios),
        "num_tracks": int(num_tracks),
        "k": list(ks),
        "conventions": conventions,
        "metrics": overall,
        "breakdowns": computed["by"],
        "omitted": acc.omitted()["overall"],
        "missing": missing,
        "per_scenario": per_scenario,
        "accumulator": acc.state_dict(),
    }


def _scenario_slots(scenario_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(unique ids [S], scenario index [N], slot [N])`` of rows grouped by scenario."""
    uniq, first, inverse = np.unique(scenario_ids, return_index=True, return_inverse=True)
    return uniq, inverse, np.arange(len(scenario_ids)) - first[inverse]


def _top_worlds(probs: torch.Tensor, budget: int) -> torch.Tensor:
    """``[S, budget]`` indices of the most probable worlds (stable: ties keep the lower index)."""
    return torch.sort(probs, dim=1, descending=True, stable=True).indices[:, :budget]


def _world_chunk(store: PredictionStore, gt: GroundTruth, rows: np.ndarray, idx: np.ndarray,
                 scen: np.ndarray, slot: np.ndarray, focal_idx: np.ndarray, ks: Sequence[int],
                 miss_threshold: float) -> dict[str, torch.Tensor]:
    """World metrics ``{name: [S]}`` of the scenarios ``0..S-1`` of one chunk.

    `rows` / `idx`: ground-truth / store rows of the chunk's scored tracks, `scen` / `slot` their
    scenario (0-based in the chunk) and actor slot, `focal_idx [S]` the store row of each focal.
    """
    s, a = int(scen.max()) + 1, int(slot.max()) + 1
    t = store.num_steps
    pred = torch.zeros((s, a, store.num_modes, t, 2), dtype=torch.float64)
    future = torch.zeros((s, a, t, 2), dtype=torch.float64)
    valid = torch.zeros((s, a, t), dtype=torch.bool)
    scored = torch.zeros((s, a), dtype=torch.bool)
    si, ai = torch.from_numpy(scen), torch.from_numpy(slot)
    pred[si, ai] = torch.from_numpy(store.trajs[idx])
    future[si, ai] = torch.from_numpy(gt.future[rows])
    valid[si, ai] = torch.from_numpy(gt.valid[rows])
    scored[si, ai] = True
    world_p = torch.from_numpy(store.probs[focal_idx])  # the focal row's probabilities
    out: dict[str, torch.Tensor] = {}
    for budget in ks:
        top = _top_worlds(world_p, budget)  # [S, b]
        gather = top[:, None, :, None, None].expand(s, a, budget, t, 2)
        res = world_metrics(pred.gather(2, gather), future, world_p.gather(1, top), scored,
                            valid=valid, miss_threshold=miss_threshold)
        out.update({f"{key}_k{budget}": res[key] for key in WORLD_KEYS})
        out[f"best_world_k{budget}"] = top.gather(1, res["best_world"][:, None])[:, 0]
        out["num_scored"] = res["num_scored"]
    return out


def _score_worlds(store, gt, ks, groups, allow_missing, miss_threshold, edges) -> dict[str, Any]:
    all_rows = np.flatnonzero(_category_mask(gt.categories, "scored"))
    all_idx = _match(store, gt, all_rows, allow_missing, "scored")
    bad = np.unique(gt.scenario_ids[all_rows[all_idx < 0]])
    keep = ~np.isin(gt.scenario_ids[all_rows], bad)
    rows, idx = all_rows[keep], all_idx[keep]
    uniq, scen, slot = _scenario_slots(gt.scenario_ids[rows])
    s = len(uniq)
    is_focal = gt.categories[rows] == TrackCategory.FOCAL
    focal_of = np.full(s, -1, dtype=np.int64)
    focal_of[scen[is_focal]] = np.flatnonzero(is_focal)
    if np.any(focal_of < 0):
        raise ValueError(f"scenario {uniq[focal_of < 0][0]} has no focal track in the ground "
                         f"truth (load it with tracks='scored')")
    parts: list[dict[str, torch.Tensor]] = []
    for c0 in range(0, s, WORLD_CHUNK):  # rows are grouped by scenario: chunks are row ranges
        c1 = min(s, c0 + WORLD_CHUNK)
        r0, r1 = np.searchsorted(scen, [c0, c1])
        parts.append(_world_chunk(store, gt, rows[r0:r1], idx[r0:r1], scen[r0:r1] - c0,
                                  slot[r0:r1], idx[focal_of[c0:c1]], ks, miss_threshold))
    per = {key: torch.cat([p[key] for p in parts]) for key in parts[0]} if parts else {}
    metrics = {key: v for key, v in per.items()
               if not key.startswith(("best_world", "num_scored"))}
    labels, cv = _labels(gt, rows[focal_of], groups, edges)
    acc = MetricAccumulator()
    if metrics:
        acc.update(metrics, groups=labels)
    per_scenario: dict[str, list] = {"scenario_ids": uniq.tolist()}
    per_scenario.update({key: _floats(v) for key, v in metrics.items()})
    pooled: dict[str, float] = {}
    for budget in ks if per else []:
        per_scenario[f"best_world_k{budget}"] = per[f"best_world_k{budget}"].tolist()
        num = per["num_scored"]
        misses = torch.nansum(per[f"actor_mr_k{budget}"] * num).round()
        pooled[f"actor_mr_pooled_k{budget}"] = float(misses / num.sum())
    per_scenario["num_scored"] = np.bincount(scen, minlength=s).tolist()
    per_scenario["cv_fde"] = _floats(cv)
    missing = _missing_report(store, gt, all_rows, all_idx, bad)
    conventions = {"tracks": "scored", "world_probabilities": "focal row",
                   "renormalize": False, "miss_threshold": miss_threshold,
                   "best_world": "min mean FDE, used for every metric",
                   "actor_mr": "mean over scenarios; actor_mr_pooled_k*: pooled over actors"}
    return _result("av2_multi", ks, acc, s, len(rows), conventions, missing, per_scenario,
                   pooled)


# --- ensembles -------------------------------------------------------------------------------


def _check_compatible(stores: Sequence[PredictionStore]) -> None:
    if len(stores) < 1:
        raise ValueError("ensemble_stores needs at least one store")
    ref = stores[0]
    for i, st in enumerate(stores[1:], start=1):
        pa, pb = ref.provenance, st.provenance
        if (pa.dataset, pa.split) != (pb.dataset, pb.split):
            raise ValueError(f"store {i} is {pb.dataset}/{pb.split}, store 0 is "
                             f"{pa.dataset}/{pa.split}: cannot ensemble different splits")
        if st.trajs.shape[1:] != ref.trajs.shape[1:]:
            raise ValueError(f"store {i} has [K, T, 2] = {st.trajs.shape[1:]}, store 0 has "
                             f"{ref.trajs.shape[1:]}")
        if not np.array_equal(st.scenarios(), ref.scenarios()):
            diff = np.setxor1d(st.scenarios(), ref.scenarios())
            raise ValueError(f"store {i} covers other scenarios than store 0 ({len(diff)} "
                             f"differ, e.g. {diff[:3].tolist()})")
        mine, theirs = pair_codes(ref.pairs(), st.pairs())
        if not np.array_equal(np.sort(mine), np.sort(theirs)):
            raise ValueError(f"store {i} has other (scenario, track) rows than store 0 "
                             f"({len(st)} vs {len(ref)} rows)")


def ensemble_stores(
    stores: Sequence[PredictionStore],
    k: int = 6,
    features: str | Sequence[int] = "endpoint",
    init: str = "kmeans++",
    seed: int = 0,
    multi_world: bool = False,
    reference_model: int = 0,
) -> PredictionStore:
    """Probability-weighted K-means ensemble of M stores of one split (reference section 8).

    Per track (``multi_world=False``, `kmeans_ensemble`): the M*K city-frame modes are pooled
    and clustered into `k` modes. ``multi_world=True`` (`kmeans_ensemble_worlds`) clusters
    whole worlds of each scenario (world probabilities = each store's focal row, features over
    its FOCAL and SCORED tracks); every row of a scenario then gets the world probabilities.
    `features`: ``"endpoint"`` (alias ``"endpoints"``), ``"trajectory"`` or step indices.
    Raises ``ValueError`` for stores of different datasets, splits, scenarios or tracks.
    The result's provenance: predictor ``"ensemble"``, ``extra["members"]`` = the members'.
    """
    _check_compatible(stores)
    feats = "endpoint" if features == "endpoints" else features
    ref = stores[0]
    aligned = [ref] + [st.take(match_pairs(st.pairs(), ref.pairs())) for st in stores[1:]]
    opts = dict(k=k, num_models=len(stores), features=feats, init=init, seed=seed,
                reference_model=reference_model)
    trajs = np.zeros((len(ref), k, ref.num_steps, 2))
    probs = np.zeros((len(ref), k))
    if multi_world:
        _ensemble_worlds(aligned, opts, trajs, probs)
    else:
        for r0 in range(0, len(ref), ENSEMBLE_CHUNK_ROWS):  # bounds the pooled copy
            r1 = min(len(ref), r0 + ENSEMBLE_CHUNK_ROWS)
            trajs[r0:r1], probs[r0:r1] = kmeans_ensemble(
                np.concatenate([s.trajs[r0:r1] for s in aligned], axis=1),
                np.concatenate([s.probs[r0:r1] for s in aligned], axis=1), **opts)
    params = {"k": k, "features": feats if isinstance(feats, str) else list(feats),
              "init": init, "seed": seed, "multi_world": multi_world,
              "reference_model": reference_model}
    members = [s.provenance.to_dict() for s in stores]
    digest = hashlib.sha256(json.dumps([params, [m["config_hash"] for m in members],
                                        [m["run_id"] for m in members]]).encode()).hexdigest()
    prov = Provenance(dataset=ref.provenance.dataset, split=ref.provenance.split,
                      predictor="ensemble", config_hash=digest[:16],
                      extra={"members": members, "ensemble": params})
    return PredictionStore(ref.scenario_ids, ref.track_ids, ref.categories, trajs, probs, prov)


def _ensemble_worlds(aligned: Sequence[PredictionStore], opts: Mapping[str, Any],
                     trajs: np.ndarray, probs: np.ndarray) -> None:
    """Multi-world ensemble of row-aligned stores into ``trajs [R, k, T, 2]``, ``probs [R, k]``.

    Scenarios are independent, so they are processed in chunks of `WORLD_CHUNK`.
    """
    ref = aligned[0]
    uniq, scen, slot = _scenario_slots(ref.scenario_ids)
    s = len(uniq)
    is_focal = ref.categories == TrackCategory.FOCAL
    focal_of = np.full(s, -1, dtype=np.int64)
    focal_of[scen[is_focal]] = np.flatnonzero(is_focal)
    if np.any(focal_of < 0):
        raise ValueError(f"multi-world ensembling needs a focal row per scenario; scenario "
                         f"{uniq[focal_of < 0][0]} has none")
    m, kk, t = len(aligned), ref.num_modes, ref.num_steps
    for c0 in range(0, s, WORLD_CHUNK):  # rows are grouped by scenario: chunks are row ranges
        c1 = min(s, c0 + WORLD_CHUNK)
        r0, r1 = np.searchsorted(scen, [c0, c1])
        sc, sl = scen[r0:r1] - c0, slot[r0:r1]
        pooled = np.zeros((c1 - c0, int(sl.max()) + 1, m * kk, t, 2))
        for i, st in enumerate(aligned):  # loop over the M members only
            pooled[sc, sl, i * kk:(i + 1) * kk] = st.trajs[r0:r1]
        world_p = np.concatenate([st.probs[focal_of[c0:c1]] for st in aligned], axis=1)
        scored = np.zeros(pooled.shape[:2], dtype=bool)
        scored[sc, sl] = ref.categories[r0:r1] >= TrackCategory.SCORED
        out, p = kmeans_ensemble_worlds(pooled, world_p, scored, **opts)
        trajs[r0:r1], probs[r0:r1] = out[sc, sl], p[sc]


__all__ = [
    "DIFFICULTY_EDGES",
    "GROUPS",
    "PROTOCOLS",
    "GroundTruth",
    "ensemble_stores",
    "load_ground_truth",
    "scene_ground_truth",
    "score_store",
]
