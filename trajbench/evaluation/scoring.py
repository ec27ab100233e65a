"""Scores of a prediction store against the ground truth of its split.

Ground truth comes from `trajbench.evaluation.ground_truth` (`load_ground_truth`, city
frame); ensembles of stores from `trajbench.evaluation.ensemble_stores`.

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

  **Probabilities are checked** per scored forecast (a track row; av2_multi: a scenario's world
  probabilities) before scoring, and the first offender is a one-line ``ValueError`` naming its
  scenario and track and the number of forecasts affected: they must be finite and >= 0; av2 /
  av2_multi use them as given, so they must also be <= 1 and sum to 1 within
  `PROB_SUM_TOLERANCE` (1e-3, absolute); av1 renormalises the top-k by definition, so there
  (and with ``renormalize``) they need only a positive sum (all zero is refused).
  ``renormalize`` (``--renormalize``) divides each av2 / av2_multi forecast's probabilities by
  their sum before scoring (av2's ``normalize=True``); under av1 it changes nothing. The result
  records it (``"renormalized"``).

  Means are exact (`MetricAccumulator`); every metric name carries the budget suffix
  (``min_fde_k6``). The single-agent protocols score the focal track by default
  (``agents="scored"`` / ``"all"`` score more tracks, with a per-category breakdown).
  **Non-finite predictions** keep the official convention (a NaN / inf mode never wins; a track
  without a finite kept mode gets +inf errors and a miss, so the means it enters are +inf) and
  are counted: ``non_finite_tracks`` (per metric) and ``non_finite_predictions``.

* `score_split` scores a store against the ground truth of a whole split and is exact about
  what it scored (`Coverage`): a store of another split, a split scenario without predictions,
  a store scenario that is not in the split or a scored track without a prediction raise a
  one-line `CoverageError` naming the first ids and the counts, unless ``allow_partial``, which
  scores the scenarios both hold and lists the rest under ``coverage``. ``trajbench score``
  (stores and submission files alike) goes through it; `score_summary` is its printed summary.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from trajbench.adapter import DatasetAdapter
from trajbench.evaluation.ground_truth import (
    GroundTruth,
    category_mask,
    ground_truth_chunks,
    scenario_file_map,
)
from trajbench.evaluation.results import json_safe
from trajbench.evaluation.store import (
    PredictionStore,
    match_pairs,
    scenario_slots,
)
from trajbench.evaluation.store_files import CHUNK_SCENARIOS, StoreReader, open_store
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
from trajbench.scene import TrackCategory

PROTOCOLS = ("av1", "av2", "av2_multi")
GROUPS = ("category", "object_type", "city", "difficulty")
#: default difficulty-bin edges (m) of the model-free constant-velocity FDE
DIFFICULTY_EDGES = (1.0, 2.0, 4.0, 8.0)
#: per-scenario world metrics that are averaged over scenarios
WORLD_KEYS = ("avg_min_ade", "avg_min_fde", "actor_mr", "avg_brier_min_fde",
              "actor_collision_rate")
#: scenarios per chunk of multi-world scoring (bounds the padded [S, A, K, T, 2] copy)
WORLD_CHUNK = 1024
#: ids named in a coverage error or note (the rest are counted)
SHOWN_IDS = 3
#: rows per chunk of the non-finite check (bounds the [rows, K, T, 2] copy)
FINITE_CHUNK_ROWS = 1 << 14
#: largest ``|sum - 1|`` of a forecast's probabilities that av2 / av2_multi accept as given
#: (absolute): float32 softmax rounding passes, a real error (a sum of 0.5, or 6) does not
PROB_SUM_TOLERANCE = 1e-3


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
            f"(e.g. scenario {gt.scenario_ids[first]}, track {gt.track_ids[first]}); "
            f"--allow-partial scores the rest")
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


def _broken(store: PredictionStore, idx: np.ndarray) -> np.ndarray:
    """``[len(idx)]`` bool: store rows `idx` with a non-finite coordinate in some mode."""
    out = np.zeros(len(idx), dtype=bool)
    for r0 in range(0, len(idx), FINITE_CHUNK_ROWS):
        rows = idx[r0:r0 + FINITE_CHUNK_ROWS]
        out[r0:r0 + len(rows)] = ~np.isfinite(store.trajs[rows]).reshape(len(rows), -1).all(1)
    return out


def _non_finite(store: PredictionStore, idx: np.ndarray,
                metrics: Mapping[str, torch.Tensor]) -> dict[str, Any]:
    """``non_finite_tracks`` (+inf values per metric) and ``non_finite_predictions`` (the
    scored store rows `idx` with a non-finite coordinate: count and first few ids)."""
    bad = idx[_broken(store, idx)]
    return {
        "non_finite_tracks": {name: int(torch.isposinf(v).sum()) for name, v in metrics.items()},
        "non_finite_predictions": {
            "tracks": len(bad),
            "first": [[str(store.scenario_ids[r]), str(store.track_ids[r])]
                      for r in bad[:SHOWN_IDS].tolist()]},
    }


def _fmt(values: np.ndarray) -> str:
    return "[" + ", ".join(f"{v:.6g}" for v in values.tolist()) + "]"


def check_probabilities(store: PredictionStore, idx: np.ndarray, protocol: str,
                        renormalize: bool = False) -> None:
    """Refuse (one-line ``ValueError``) the store rows `idx` whose probabilities `protocol`
    cannot score: not finite, negative, all zero; for av2 / av2_multi without `renormalize`
    also a value above 1 or a sum off 1 by more than `PROB_SUM_TOLERANCE`. Names the first
    offender (scenario, track) and counts them; av2_multi passes the focal rows (the worlds)."""
    if not len(idx):
        return
    p = store.probs[idx]
    finite = np.isfinite(p).all(1)
    safe = np.where(np.isfinite(p), p, 0.0)
    total = safe.sum(1)
    negative = finite & (safe < 0).any(1)
    zero = finite & ~negative & (total <= 0)
    as_given = protocol != "av1" and not renormalize
    off = (finite & ~negative & ~zero & as_given
           & ((np.abs(total - 1.0) > PROB_SUM_TOLERANCE) | (safe > 1).any(1)))
    bad = ~finite | negative | zero | off
    if not bad.any():
        return
    i = int(np.flatnonzero(bad)[0])
    r = int(idx[i])
    multi = protocol == "av2_multi"
    what = "world probabilities (the focal track's)" if multi else "probabilities"
    unit = "scenario(s)" if multi else "forecast(s)"
    fix = ("--renormalize divides each forecast's probabilities by their sum" if as_given
           else "give every forecast a positive probability")
    if not finite[i]:
        reason = f"are not finite {_fmt(p[i])}"
        fix = "fix the predictions"
    elif negative[i]:
        reason = f"are negative {_fmt(p[i])}"
        fix = "fix the predictions"
    elif zero[i]:
        why = ("av1 renormalises the top-k probabilities, which needs a positive sum"
               if protocol == "av1" else
               "--renormalize divides them by their sum, which needs a positive sum"
               if renormalize else
               f"{protocol} uses them as given: they must sum to 1 within "
               f"{PROB_SUM_TOLERANCE:g}")
        reason = f"are all zero ({why})"
        fix = "give every forecast a positive probability"
    elif abs(total[i] - 1.0) > PROB_SUM_TOLERANCE:
        reason = (f"sum to {total[i]:.6g} ({protocol} uses them as given: they must sum to 1 "
                  f"within {PROB_SUM_TOLERANCE:g})")
    else:
        reason = f"exceed 1 {_fmt(p[i])} ({protocol} uses them as given)"
    raise ValueError(f"scenario {store.scenario_ids[r]}, track {store.track_ids[r]}: the {what} "
                     f"{reason}; {int(bad.sum())} of {len(idx)} scored {unit} have invalid "
                     f"probabilities; {fix}")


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
    renormalize: bool = False,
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
        renormalize: divide each forecast's probabilities by their sum (av2 / av2_multi; av1
            renormalises the top-k anyway). Without it av2 / av2_multi refuse probabilities
            that do not sum to 1 within `PROB_SUM_TOLERANCE` (`check_probabilities`).

    Returns:
        ``{"protocol", "num_scenarios", "num_tracks", "k", "conventions", "metrics" (overall
        means, with ``n``), "breakdowns" ({group: {label: means}}), "omitted" (NaN counts),
        "non_finite_tracks" ({metric: number of scored rows, tracks or av2_multi scenarios,
        whose value is +inf because of non-finite predictions}), "non_finite_predictions"
        ({"tracks": scored tracks with a non-finite coordinate in some mode, "first": [[scenario,
        track], ...]}), "missing" ({"scenarios", "tracks", "scenarios_dropped",
        "not_in_ground_truth", and "scenarios_without_focal" where scored scenes' focal tracks
        had no prediction}), "per_scenario" ({"scenario_ids": [...], metric: [...]} of the
        focal track, or of the worlds for av2_multi, plus ``cv_fde``), "renormalized" (bool),
        "provenance",
        "accumulator" (state_dict)}``. Float values may be NaN / inf in memory; write them with
        `trajbench.evaluation.results.dumps_strict` (null, and where, in the file).
        A store scenario that `gt` lacks is listed (``not_in_ground_truth``), not an error: this
        is what ``evaluate_model`` relies on (ground truth that failed to load); `score_split`
        is the strict, split-level entry point.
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
                               difficulty_edges, renormalize)
    else:
        result = _score_single(store, gt, protocol, ks, groups, agents, allow_missing,
                               miss_threshold, difficulty_edges, renormalize)
    result["renormalized"] = bool(renormalize)
    result["provenance"] = store.provenance.to_dict()
    return result


def _score_single(store, gt, protocol, ks, groups, agents, allow_missing, miss_threshold,
                  edges, renormalize) -> dict[str, Any]:
    all_rows = np.flatnonzero(category_mask(gt.categories, agents))
    all_idx = _match(store, gt, all_rows, allow_missing, agents)
    ok = all_idx >= 0
    rows, idx = all_rows[ok], all_idx[ok]
    dropped = np.setdiff1d(gt.scenario_ids[all_rows], gt.scenario_ids[rows])
    check_probabilities(store, idx, protocol, renormalize)
    probs = store.probs[idx]
    if renormalize and protocol != "av1":  # av1 renormalises the top-k itself (exactly)
        probs = probs / probs.sum(1, keepdims=True)
    acc = MetricAccumulator()
    labels, cv = _labels(gt, rows, groups, edges)
    metrics: dict[str, torch.Tensor] = {}
    if len(rows):
        metrics = displacement_metrics(
            torch.from_numpy(store.trajs[idx]), torch.from_numpy(gt.future[rows]),
            torch.from_numpy(probs), k=ks, valid=torch.from_numpy(gt.valid[rows]),
            miss_threshold=miss_threshold, renormalize=protocol == "av1")
        acc.update(metrics, groups=labels)
    focal = gt.categories[rows] == TrackCategory.FOCAL
    per_scenario: dict[str, list] = {"scenario_ids": gt.scenario_ids[rows[focal]].tolist()}
    per_scenario.update({name: _floats(v.numpy()[focal]) for name, v in metrics.items()})
    per_scenario["cv_fde"] = _floats(cv[focal])
    if agents != "focal":  # means over every scored track (av1's metrics too)
        per_scenario.update(_track_sums(gt.scenario_ids[rows], gt.scenario_ids[rows[focal]],
                                        metrics))
    missing = _missing_report(store, gt, all_rows, all_idx, dropped)
    # scored scenes whose focal track had no prediction (--allow-missing) have no per-scenario
    # entry: `trajbench.evaluation.statistics.scenario_values` refuses them, saying so
    num_scenarios = len(np.unique(gt.scenario_ids[rows]))
    headless = num_scenarios - len(per_scenario["scenario_ids"])
    if headless:
        missing["scenarios_without_focal"] = int(headless)
    conventions = {"tracks": agents, "renormalize": protocol == "av1",
                   "probabilities": _prob_convention(protocol, renormalize),
                   "miss_threshold": miss_threshold, "best_mode": "min FDE among the top-k",
                   "non_finite": "a non-finite ADE / FDE of a mode counts as +inf: it never "
                                 "wins, and a track without a finite kept mode has +inf errors "
                                 "(and a miss)"}
    return _result(protocol, ks, acc, num_scenarios, len(rows),
                   conventions, missing, per_scenario, _non_finite(store, idx, metrics))


def _track_sums(row_scenarios: np.ndarray, focal_scenarios: np.ndarray,
                metrics: Mapping[str, torch.Tensor]) -> dict[str, list]:
    """Per scenario, in the order of `focal_scenarios`: ``num_tracks`` (its scored tracks) and,
    per metric, ``track_sum_<metric>`` (the sum of the values the mean keeps: +inf where one is
    +inf) and, where the mean leaves some values out (NaN, -inf), ``track_n_<metric>`` (the
    values kept). Over scenarios, sum / count is the overall mean over tracks: what
    `trajbench.evaluation.statistics` resamples scene by scene."""
    uniq, inverse = np.unique(row_scenarios, return_inverse=True)
    pos = np.searchsorted(uniq, focal_scenarios)
    size = len(uniq)
    out: dict[str, list] = {"num_tracks": np.bincount(inverse, minlength=size)[pos].tolist()}
    for name, tensor in metrics.items():
        values = tensor.numpy().astype(np.float64)
        finite, posinf = np.isfinite(values), np.isposinf(values)
        sums = np.bincount(inverse, weights=np.where(finite, values, 0.0), minlength=size)
        infinite = np.bincount(inverse, weights=posinf.astype(np.float64), minlength=size) > 0
        out[f"track_sum_{name}"] = _floats(np.where(infinite, np.inf, sums)[pos])
        if not np.all(finite | posinf):
            kept = np.bincount(inverse, weights=(finite | posinf).astype(np.float64),
                               minlength=size)
            out[f"track_n_{name}"] = kept[pos].astype(np.int64).tolist()
    return out


def _prob_convention(protocol: str, renormalize: bool) -> str:
    if protocol == "av1":
        return ("finite, >= 0, positive sum; the top-k renormalised by the protocol"
                + (" (--renormalize changes nothing)" if renormalize else ""))
    if renormalize:
        return "finite, >= 0, positive sum; divided by their sum before scoring (--renormalize)"
    return f"finite, in [0, 1], sum 1 within {PROB_SUM_TOLERANCE:g}; used as given"


def _result(protocol, ks, acc, num_scenarios, num_tracks, conventions, missing, per_scenario,
            non_finite: Mapping[str, Any],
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
        **non_finite,
        "missing": missing,
        "per_scenario": per_scenario,
        "accumulator": acc.state_dict(),
    }


def _top_worlds(probs: torch.Tensor, budget: int) -> torch.Tensor:
    """``[S, budget]`` indices of the most probable worlds (stable: ties keep the lower index)."""
    return torch.sort(probs, dim=1, descending=True, stable=True).indices[:, :budget]


def _world_chunk(store: PredictionStore, gt: GroundTruth, rows: np.ndarray, idx: np.ndarray,
                 scen: np.ndarray, slot: np.ndarray, focal_idx: np.ndarray, ks: Sequence[int],
                 miss_threshold: float, renormalize: bool) -> dict[str, torch.Tensor]:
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
    if renormalize:
        world_p = world_p / world_p.sum(1, keepdim=True)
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


def _score_worlds(store, gt, ks, groups, allow_missing, miss_threshold, edges,
                  renormalize) -> dict[str, Any]:
    all_rows = np.flatnonzero(category_mask(gt.categories, "scored"))
    all_idx = _match(store, gt, all_rows, allow_missing, "scored")
    bad = np.unique(gt.scenario_ids[all_rows[all_idx < 0]])
    keep = ~np.isin(gt.scenario_ids[all_rows], bad)
    rows, idx = all_rows[keep], all_idx[keep]
    uniq, scen, slot = scenario_slots(gt.scenario_ids[rows])
    s = len(uniq)
    is_focal = gt.categories[rows] == TrackCategory.FOCAL
    focal_of = np.full(s, -1, dtype=np.int64)
    focal_of[scen[is_focal]] = np.flatnonzero(is_focal)
    if np.any(focal_of < 0):
        raise ValueError(f"scenario {uniq[focal_of < 0][0]} has no focal track in the ground "
                         f"truth (load it with tracks='scored')")
    check_probabilities(store, idx[focal_of], "av2_multi", renormalize)
    parts: list[dict[str, torch.Tensor]] = []
    for c0 in range(0, s, WORLD_CHUNK):  # rows are grouped by scenario: chunks are row ranges
        c1 = min(s, c0 + WORLD_CHUNK)
        r0, r1 = np.searchsorted(scen, [c0, c1])
        parts.append(_world_chunk(store, gt, rows[r0:r1], idx[r0:r1], scen[r0:r1] - c0,
                                  slot[r0:r1], idx[focal_of[c0:c1]], ks, miss_threshold,
                                  renormalize))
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
    pooled_counts: dict[str, list[int]] = {}
    for budget in ks if per else []:
        per_scenario[f"best_world_k{budget}"] = per[f"best_world_k{budget}"].tolist()
        num = per["num_scored"]
        misses = torch.nansum(per[f"actor_mr_k{budget}"] * num).round()
        pooled[f"actor_mr_pooled_k{budget}"] = float(misses / num.sum())
        pooled_counts[f"actor_mr_pooled_k{budget}"] = [int(misses), int(num.sum())]
    per_scenario["num_scored"] = np.bincount(scen, minlength=s).tolist()
    per_scenario["cv_fde"] = _floats(cv)
    missing = _missing_report(store, gt, all_rows, all_idx, bad)
    conventions = {"tracks": "scored", "world_probabilities": "focal row",
                   "renormalize": False, "miss_threshold": miss_threshold,
                   "probabilities": _prob_convention("av2_multi", renormalize),
                   "best_world": "min mean FDE, used for every metric",
                   "actor_mr": "mean over scenarios; actor_mr_pooled_k*: pooled over actors",
                   "non_finite": "a world with a non-finite scored track counts as +inf: it "
                                 "never wins, and a scenario without a finite kept world has "
                                 "+inf errors"}
    result = _result("av2_multi", ks, acc, s, len(rows), conventions, missing, per_scenario,
                     _non_finite(store, idx, metrics), pooled)
    result["pooled_counts"] = pooled_counts
    return result


# --- merging the scores of chunks ----------------------------------------------------------------


def merge_scores(parts: Sequence[Mapping[str, Any]],
                 extra_scenarios: Sequence[str] = ()) -> dict[str, Any]:
    """One `score_store` result of the results of disjoint, ascending scenario chunks.

    Bit for bit what one call on the whole store gives: means come from the merged exact
    accumulators, per-scenario lists are concatenated (chunks ascending), counts add up, pooled
    miss rates are recomputed from their merged counts. `extra_scenarios`: store scenarios that
    no chunk saw (after the last one), added to ``missing["not_in_ground_truth"]``.
    """
    if not parts:
        raise ValueError("merge_scores needs at least one result")
    first = parts[0]
    acc = MetricAccumulator()
    for part in parts:
        acc.merge(MetricAccumulator.from_state_dict(part["accumulator"]))
    computed = acc.compute()
    overall = dict(computed["overall"])
    counts: dict[str, list[int]] = {}
    for part in parts:
        for name, (hits, total) in part.get("pooled_counts", {}).items():
            have = counts.setdefault(name, [0, 0])
            have[0], have[1] = have[0] + hits, have[1] + total
    for name, (hits, total) in counts.items():
        overall[name] = hits / total
    keys = list(dict.fromkeys(k for part in parts for k in part["per_scenario"]))
    per_scenario = {k: [v for part in parts for v in _per_scenario_column(part, k)]
                    for k in keys}
    non_finite_tracks: dict[str, int] = {}
    for part in parts:
        for name, n in part["non_finite_tracks"].items():
            non_finite_tracks[name] = non_finite_tracks.get(name, 0) + int(n)
    broken = [row for part in parts for row in part["non_finite_predictions"]["first"]]
    missing = {
        "scenarios": [s for part in parts for s in part["missing"]["scenarios"]],
        "tracks": sum(int(part["missing"]["tracks"]) for part in parts),
        "scenarios_dropped": [s for part in parts for s in part["missing"]["scenarios_dropped"]],
        "not_in_ground_truth": sorted(
            [s for part in parts for s in part["missing"]["not_in_ground_truth"]]
            + [str(s) for s in extra_scenarios]),
    }
    headless = sum(int(part["missing"].get("scenarios_without_focal", 0)) for part in parts)
    if headless:
        missing["scenarios_without_focal"] = headless
    merged = {
        **{k: v for k, v in first.items() if k not in ("accumulator", "pooled_counts")},
        "num_scenarios": sum(int(part["num_scenarios"]) for part in parts),
        "num_tracks": sum(int(part["num_tracks"]) for part in parts),
        "metrics": overall,
        "breakdowns": computed["by"],
        "omitted": acc.omitted()["overall"],
        "non_finite_tracks": non_finite_tracks,
        "non_finite_predictions": {
            "tracks": sum(int(part["non_finite_predictions"]["tracks"]) for part in parts),
            "first": broken[:SHOWN_IDS]},
        "missing": missing,
        "per_scenario": per_scenario,
        "accumulator": acc.state_dict(),
    }
    if counts:
        merged["pooled_counts"] = counts
    return merged


def _per_scenario_column(part: Mapping[str, Any], key: str) -> list:
    """One chunk's per-scenario list `key`; a chunk without ``track_n_<metric>`` kept every
    value of its tracks, so its counts are its ``num_tracks``."""
    per = part["per_scenario"]
    if key in per:
        return list(per[key])
    if key.startswith("track_n_"):
        return list(per.get("num_tracks", []))
    return []


# --- split-level scoring -----------------------------------------------------------------------


class CoverageError(ValueError):
    """A store that does not match the split it is scored against (one line: ids and counts)."""


def _ids(values: Sequence[str]) -> str:
    """The first `SHOWN_IDS` of `values`, comma-separated (``...`` when there are more)."""
    head = ", ".join(str(v) for v in values[:SHOWN_IDS])
    return head + (", ..." if len(values) > SHOWN_IDS else "")


@dataclass(frozen=True)
class Coverage:
    """What a store covers of a split: scenario ids (sorted) and the tracks a protocol scores.

    ``tracks``: the tracks the protocol scores (``"focal"``, or ``"scored"`` = FOCAL and SCORED
    for av2_multi); ``missing_tracks``: those of the scenarios both hold that have no prediction
    (``[scenario, track]``); ``no_ground_truth``: scenarios both hold whose ground truth failed
    to load (listed in ``ground_truth_failures``; not scored, not an error).
    """

    split: str
    store_split: str
    split_scenarios: int
    store_scenarios: int
    tracks: str
    missing_scenarios: list[str]
    extra_scenarios: list[str]
    missing_tracks: list[list[str]]
    no_ground_truth: list[str]

    @property
    def complete(self) -> bool:
        """Same split, same scenarios, every scored track predicted."""
        return (self.split == self.store_split and not self.missing_scenarios
                and not self.extra_scenarios and not self.missing_tracks)

    def problems(self) -> list[str]:
        """One phrase per way the store and the split differ (empty when `complete`)."""
        out = []
        if self.store_split != self.split:
            out.append(f"its provenance split is {self.store_split!r}, not {self.split!r}")
        if self.missing_scenarios:
            out.append(f"{len(self.missing_scenarios)} of the split's {self.split_scenarios} "
                       f"scenario(s) have no prediction ({_ids(self.missing_scenarios)})")
        if self.extra_scenarios:
            out.append(f"{len(self.extra_scenarios)} of its {self.store_scenarios} scenario(s) "
                       f"are not in the split ({_ids(self.extra_scenarios)})")
        if self.missing_tracks:
            shown = [f"scenario {s} track {t}" for s, t in self.missing_tracks]
            out.append(f"{len(self.missing_tracks)} {self.tracks} track(s) have no prediction "
                       f"({_ids(shown)})")
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"complete": self.complete, "split": self.split, "store_split": self.store_split,
                "split_scenarios": self.split_scenarios, "store_scenarios": self.store_scenarios,
                "tracks": self.tracks, "missing_scenarios": self.missing_scenarios,
                "extra_scenarios": self.extra_scenarios, "missing_tracks": self.missing_tracks,
                "no_ground_truth": self.no_ground_truth}


def split_scenarios(adapter: DatasetAdapter, root: str | Path, split: str) -> np.ndarray:
    """Sorted unique scenario ids of `split` under `root` (``adapter.scenario_id`` of each file)."""
    return np.unique(np.array(list(scenario_file_map(adapter, root, split)), dtype=str))


def default_protocol(adapter: DatasetAdapter, root: str | Path, split: str) -> str:
    """``av1`` for AV1-format data, else ``av2`` (single-agent)."""
    return "av1" if adapter.data_format(Path(root), split) == "av1" else "av2"


def score_split(
    store: PredictionStore | StoreReader | str | Path,
    adapter: DatasetAdapter,
    root: str | Path,
    split: str | None = None,
    protocol: str | None = None,
    *,
    allow_partial: bool = False,
    source: str = "the store",
    progress: bool = True,
    chunk_scenarios: int = CHUNK_SCENARIOS,
    **options: Any,
) -> dict[str, Any]:
    """`score_store` of `store` against the ground truth of `split` (default: the store's),
    streamed: `chunk_scenarios` scenarios of the store and of the ground truth at a time
    (`merge_scores`; the result equals one call on the whole store). `store` may be a store in
    memory, an open `StoreReader` or a path.

    Raises `CoverageError` (one line: the first ids and the counts) when the store's provenance
    split is not `split`, when a scenario of the split has no prediction, a store scenario is
    not in the split, or a track the protocol scores (focal; FOCAL and SCORED for av2_multi)
    has no prediction; with ``allow_partial`` it scores the scenarios both hold instead and
    records the differences under ``coverage`` (`Coverage.to_dict`). No overlap at all is always
    an error. `protocol` defaults to `default_protocol`; `options` go to `score_store`.
    The result also holds ``ground_truth_failures`` (scenarios whose ground truth failed).
    """
    src = open_store(store)
    store_split = src.provenance.split
    split = split or store_split
    if split != store_split and not allow_partial:
        raise CoverageError(f"{source} holds predictions for split {store_split!r} (its "
                            f"provenance), not {split!r}: score it with --split {store_split}, "
                            f"or --allow-partial to score the scenarios both hold")
    files = scenario_file_map(adapter, root, split)
    ids = np.unique(np.array(list(files), dtype=str))
    have = src.scenarios()
    both = np.intersect1d(have, ids)
    if not len(both):
        raise CoverageError(f"none of the {len(have)} scenario(s) of {source} "
                            f"({_ids(have.tolist())}) is a scenario of {Path(root) / split} "
                            f"({len(ids)} scenario(s)): wrong --split or --root?")
    protocol = protocol or default_protocol(adapter, root, split)
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    tracks = "scored" if protocol == "av2_multi" else "focal"
    missing_scenarios = np.setdiff1d(ids, have).tolist()
    extra_scenarios = np.setdiff1d(have, ids).tolist()
    if (missing_scenarios or extra_scenarios or split != store_split) and not allow_partial:
        raise CoverageError(_coverage_message(source, root, split, Coverage(
            split, store_split, len(ids), len(have), tracks, missing_scenarios,
            extra_scenarios, [], [])))
    chunks = [both[c:c + chunk_scenarios] for c in range(0, len(both), chunk_scenarios)]
    cursor = src.cursor()
    parts: list[dict[str, Any]] = []
    failures: list[dict[str, str]] = []
    lost: list[list[str]] = []
    loaded: list[np.ndarray] = []
    for chunk, (truth, failed) in zip(chunks, ground_truth_chunks(
            adapter, root, split, chunks, progress=progress, files=files, total=len(both),
            desc=f"score {split}"),
            strict=True):
        part = cursor.through(str(chunk[-1]))
        failures += failed
        loaded.append(truth.scenarios())
        rows = np.flatnonzero(category_mask(truth.categories, tracks))
        gone = rows[match_pairs(part.pairs(), (truth.scenario_ids[rows],
                                               truth.track_ids[rows])) < 0]
        lost += [[str(truth.scenario_ids[r]), str(truth.track_ids[r])] for r in gone.tolist()]
        if lost and not allow_partial:
            continue  # refused below: only the coverage is still collected
        parts.append(score_store(part, truth, protocol=protocol, allow_missing=allow_partial,
                                 **options))
    tail = cursor.rest().scenarios().tolist()  # store scenarios after the split's last
    coverage = Coverage(
        split=split, store_split=store_split, split_scenarios=len(ids),
        store_scenarios=len(have), tracks=tracks, missing_scenarios=missing_scenarios,
        extra_scenarios=extra_scenarios, missing_tracks=lost,
        no_ground_truth=np.setdiff1d(both, np.concatenate(loaded) if loaded else both).tolist())
    if not coverage.complete and not allow_partial:
        raise CoverageError(_coverage_message(source, root, split, coverage))
    result = merge_scores(parts, extra_scenarios=tail)
    result["coverage"] = coverage.to_dict()
    result["ground_truth_failures"] = failures
    return result


def _coverage_message(source: str, root: str | Path, split: str, coverage: Coverage) -> str:
    return (f"{source} does not cover {Path(root) / split}: " + "; ".join(coverage.problems())
            + " (--allow-partial scores the scenarios both hold and lists the rest)")


def score_summary(result: Mapping[str, Any]) -> str:
    """What ``trajbench score`` prints: the protocol and overall metrics as strict JSON (null for
    a non-finite mean), then one ``note:`` line per thing that qualifies the numbers."""
    head = {"protocol": result["protocol"], **result["metrics"]}
    lines = [json.dumps(json_safe(head), indent=1, allow_nan=False)]
    cov = result.get("coverage")
    if cov and not cov["complete"]:
        lines.append(f"note: partial score (--allow-partial): {result['num_scenarios']} "
                     f"scenario(s) scored; " + "; ".join(Coverage(**{
                         k: v for k, v in cov.items() if k != "complete"}).problems())
                     + " (all ids under 'coverage' in --json)")
    if cov and cov["no_ground_truth"]:
        lines.append(f"note: {len(cov['no_ground_truth'])} scenario(s) have no readable ground "
                     f"truth and are not scored ({_ids(cov['no_ground_truth'])}; see "
                     f"'ground_truth_failures')")
    if result.get("renormalized"):
        lines.append("note: --renormalize: " + (
            "no effect under av1, which renormalises the top-k probabilities by definition"
            if result["protocol"] == "av1" else "each forecast's probabilities were divided by "
            "their sum before scoring (av2 otherwise uses them as given)"))
    broken = result.get("non_finite_predictions", {})
    if broken.get("tracks"):
        hit = {k: v for k, v in result["non_finite_tracks"].items() if v}
        shown = [f"scenario {s} track {t}" for s, t in broken["first"]]
        if hit:
            effect = ("infinite per metric (non_finite_tracks): "
                      + ", ".join(f"{k} {v}" for k, v in hit.items())
                      + "; those means are infinite, null in the JSON")
        else:
            effect = "no metric is infinite (a finite mode won every time)"
        lines.append(f"note: {broken['tracks']} scored track(s) have non-finite predictions "
                     f"({_ids(shown)}{', ...' if broken['tracks'] > len(shown) else ''}); by "
                     f"the official convention a non-finite mode never wins and a track without "
                     f"a finite kept mode gets infinite errors (and a miss); {effect}")
    return "\n".join(lines)


__all__ = ["DIFFICULTY_EDGES", "GROUPS", "PROB_SUM_TOLERANCE", "PROTOCOLS", "Coverage",
           "CoverageError", "check_probabilities", "default_protocol", "merge_scores",
           "score_split",
           "score_store", "score_summary", "split_scenarios"]
