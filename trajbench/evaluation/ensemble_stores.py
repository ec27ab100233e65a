"""K-means ensembles of prediction stores of one split (reference section 8).

`ensemble_stores` aligns M stores row by row (refusing different datasets, splits, scenarios or
tracks) and clusters their pooled modes with `trajbench.ensemble`: per track, or whole worlds per
scenario for AV2 multi-world. Trajectories stay in the **city frame**.

**Non-finite predictions.** A member row with a NaN / inf coordinate (or a broken row of
``PredictionStore.read(..., non_finite_probs="broken")``) would carry its NaN into the merged
modes, so such stores are refused (one line naming the store, scenario and track). With
``drop_non_finite`` that member's candidates for the track (its worlds of the whole scenario
with ``multi_world``) are left out and the track is clustered from the other members' modes;
the provenance records how many (``extra["dropped_non_finite"]``). A track with no finite
member is an error either way.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from trajbench.ensemble import kmeans_ensemble, kmeans_ensemble_worlds
from trajbench.evaluation.store import (
    DEFAULT_COORDINATES,
    PredictionStore,
    Provenance,
    match_pairs,
    pair_codes,
    scenario_slots,
)
from trajbench.evaluation.store_files import CHUNK_SCENARIOS, StoreReader, StoreWriter
from trajbench.io import stable_digest
from trajbench.scene import TrackCategory

#: scenarios per chunk of multi-world ensembling (bounds the padded [S, A, M*K, T, 2] copy)
WORLD_CHUNK = 1024
#: tracks per chunk of the per-track ensemble (bounds the pooled [R, M*K, T, 2] copy)
ENSEMBLE_CHUNK_ROWS = 1 << 16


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


def _finite_rows(store: PredictionStore) -> np.ndarray:
    """``[R]`` bool: rows whose trajectories and probabilities are all finite (chunked)."""
    out = np.ones(len(store), dtype=bool)
    for r0 in range(0, len(store), ENSEMBLE_CHUNK_ROWS):
        r1 = min(len(store), r0 + ENSEMBLE_CHUNK_ROWS)
        out[r0:r1] = (np.isfinite(store.trajs[r0:r1]).reshape(r1 - r0, -1).all(1)
                      & np.isfinite(store.probs[r0:r1]).all(1))
    return out


def _what_is_broken(store: PredictionStore, row: int) -> str:
    bad = np.argwhere(~np.isfinite(store.trajs[row]))
    if len(bad):
        return f"non-finite trajectory (mode {bad[0][0]}, step {bad[0][1]})"
    return "non-finite probabilities"


def ensemble_stores(
    stores: Sequence[PredictionStore],
    k: int = 6,
    features: str | Sequence[int] = "endpoint",
    init: str = "kmeans++",
    seed: int = 0,
    multi_world: bool = False,
    reference_model: int = 0,
    *,
    drop_non_finite: bool = False,
    names: Sequence[str] | None = None,
    progress: bool = False,
    bar: tqdm | None = None,
) -> PredictionStore:
    """Probability-weighted K-means ensemble of M stores of one split (reference section 8).

    Per track (``multi_world=False``, `kmeans_ensemble`): the M*K city-frame modes are pooled
    and clustered into `k` modes. ``multi_world=True`` (`kmeans_ensemble_worlds`) clusters
    whole worlds of each scenario (world probabilities = each store's focal row, features over
    its FOCAL and SCORED tracks); every row of a scenario then gets the world probabilities.
    `features`: ``"endpoint"`` (alias ``"endpoints"``), ``"trajectory"`` or step indices.
    Raises ``ValueError`` for stores of different datasets, splits, scenarios or tracks, and for
    non-finite members unless `drop_non_finite` (module docstring). `names` (one per store,
    e.g. the paths) are used in the messages. The result's provenance: predictor
    ``"ensemble"``, ``extra["members"]`` = the members', ``extra["dropped_non_finite"]`` with
    `drop_non_finite`: ``{"candidates": (member, track) pairs left out, "modes": their modes,
    "tracks" / "scenarios": those affected, "by_member": candidates per member}``. `bar`: an
    open progress bar to advance instead of a new one (`ensemble_files`).
    """
    _check_compatible(stores)
    feats = "endpoint" if features == "endpoints" else features
    labels = list(names) if names is not None else [f"store {i}" for i in range(len(stores))]
    ref = stores[0]
    aligned = [ref] + [st.take(match_pairs(st.pairs(), ref.pairs())) for st in stores[1:]]
    keep = np.stack([_finite_rows(st) for st in aligned], axis=1)  # [R, M]
    if multi_world:  # a world is joint: one broken track drops the member's whole scenario
        uniq, scen, _ = scenario_slots(ref.scenario_ids)
        per_scen = np.ones((len(uniq), len(stores)), dtype=bool)
        np.logical_and.at(per_scen, scen, keep)
        keep_rows = per_scen[scen]
    else:
        keep_rows = keep
    if not keep.all() and not drop_non_finite:
        r, i = map(int, np.argwhere(~keep)[0])
        raise ValueError(f"{labels[i]}: scenario {ref.scenario_ids[r]}, track "
                         f"{ref.track_ids[r]}: {_what_is_broken(aligned[i], r)} "
                         f"({int((~keep[:, i]).sum())} track(s) of this store); refusing to "
                         f"ensemble it (--drop-non-finite / drop_non_finite=True leaves such "
                         f"candidates out)")
    opts: dict[str, Any] = dict(k=k, num_models=len(stores), features=feats, init=init,
                                seed=seed, reference_model=reference_model)
    trajs = np.zeros((len(ref), k, ref.num_steps, 2))
    probs = np.zeros((len(ref), k))
    run = _ensemble_worlds if multi_world else _ensemble_tracks
    unit = "scenarios" if multi_world else "tracks"
    total = len(np.unique(ref.scenario_ids)) if multi_world else len(ref)
    own_bar = bar is None
    if bar is None:
        bar = tqdm(total=total, desc="ensemble", unit=unit, disable=not progress)
    if keep_rows.all():
        run(aligned, opts, trajs, probs, bar)
    else:
        patterns, inverse = np.unique(keep_rows, axis=0, return_inverse=True)
        for j, pattern in enumerate(patterns):
            rows = np.flatnonzero(inverse.reshape(-1) == j)
            members = np.flatnonzero(pattern)
            if not len(members):
                r = int(rows[0])
                raise ValueError(f"scenario {ref.scenario_ids[r]}, track {ref.track_ids[r]}: "
                                 f"every store's prediction is non-finite; nothing to ensemble "
                                 f"({len(rows)} such track(s))")
            ref_pos = np.flatnonzero(members == reference_model)
            sub_opts = {**opts, "num_models": len(members),
                        "reference_model": int(ref_pos[0]) if len(ref_pos) else 0}
            sub_t, sub_p = np.zeros((len(rows), k, ref.num_steps, 2)), np.zeros((len(rows), k))
            run([aligned[m].take(rows) for m in members.tolist()], sub_opts, sub_t, sub_p, bar)
            trajs[rows], probs[rows] = sub_t, sub_p
    if own_bar:
        bar.close()
    prov = ensemble_provenance([st.provenance for st in stores], k, feats, init, seed,
                               multi_world, reference_model,
                               _dropped(keep_rows, ref) if drop_non_finite else None)
    return PredictionStore(ref.scenario_ids, ref.track_ids, ref.categories, trajs, probs, prov)


def _dropped(keep_rows: np.ndarray, ref: PredictionStore) -> dict[str, Any]:
    """The ``dropped_non_finite`` record of a ``[R, M]`` keep mask over `ref`'s rows."""
    dropped = ~keep_rows
    hit = dropped.any(1)
    return {"candidates": int(dropped.sum()), "modes": int(dropped.sum()) * ref.num_modes,
            "tracks": int(hit.sum()), "scenarios": len(np.unique(ref.scenario_ids[hit])),
            "by_member": dropped.sum(0).tolist()}


def ensemble_provenance(members: Sequence[Provenance], k: int, feats: str | Sequence[int],
                        init: str, seed: int, multi_world: bool, reference_model: int,
                        dropped: Mapping[str, Any] | None) -> Provenance:
    """The provenance of an ensemble of members of provenances `members`: predictor
    ``"ensemble"``, the members' provenances and the parameters (and `dropped`)."""
    ref = members[0]
    params = {"k": k, "features": feats if isinstance(feats, str) else list(feats),
              "init": init, "seed": seed, "multi_world": multi_world,
              "reference_model": reference_model}
    members_prov = [m.to_dict() for m in members]
    digest = stable_digest([params, [m["config_hash"] for m in members_prov],
                            [m["run_id"] for m in members_prov]])
    extra: dict[str, Any] = {"members": members_prov, "ensemble": params}
    if dropped is not None:
        extra["dropped_non_finite"] = dict(dropped)
    return Provenance(dataset=ref.dataset, split=ref.split, predictor="ensemble",
                      config_hash=digest, extra=extra)


def _ensemble_tracks(aligned: Sequence[PredictionStore], opts: Mapping[str, Any],
                     trajs: np.ndarray, probs: np.ndarray, bar: tqdm) -> None:
    """Per-track ensemble of row-aligned stores into ``trajs [R, k, T, 2]``, ``probs [R, k]``;
    `bar` advances by the tracks done."""
    n = len(aligned[0])
    for r0 in range(0, n, ENSEMBLE_CHUNK_ROWS):  # bounds the pooled copy
        r1 = min(n, r0 + ENSEMBLE_CHUNK_ROWS)
        trajs[r0:r1], probs[r0:r1] = kmeans_ensemble(
            np.concatenate([s.trajs[r0:r1] for s in aligned], axis=1),
            np.concatenate([s.probs[r0:r1] for s in aligned], axis=1), **opts)
        bar.update(r1 - r0)


def _ensemble_worlds(aligned: Sequence[PredictionStore], opts: Mapping[str, Any],
                     trajs: np.ndarray, probs: np.ndarray, bar: tqdm) -> None:
    """Multi-world ensemble of row-aligned stores into ``trajs [R, k, T, 2]``, ``probs [R, k]``.

    Scenarios are independent, so they are processed in chunks of `WORLD_CHUNK` (`bar`
    advances by the scenarios done).
    """
    ref = aligned[0]
    uniq, scen, slot = scenario_slots(ref.scenario_ids)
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
        bar.update(c1 - c0)


def ensemble_files(
    members: Sequence[StoreReader | PredictionStore],
    out: str | Path,
    k: int = 6,
    features: str | Sequence[int] = "endpoint",
    init: str = "kmeans++",
    seed: int = 0,
    multi_world: bool = False,
    reference_model: int = 0,
    *,
    drop_non_finite: bool = False,
    names: Sequence[str] | None = None,
    progress: bool = False,
    chunk_scenarios: int = CHUNK_SCENARIOS,
    coordinates: str = DEFAULT_COORDINATES,
) -> tuple[Path, Provenance, int]:
    """`ensemble_stores` of M stores (files or in memory) written to the store file `out`,
    `chunk_scenarios` scenarios at a time: the members are read in step (each member's rows up
    to the last scenario of member 0's chunk), aligned and checked per chunk, clustered and
    appended, so memory is bounded by M chunks. Tracks and worlds are clustered independently
    with the same seed, so the file equals one `ensemble_stores` call on the whole stores.
    Returns ``(path, provenance, rows)``; raises as `ensemble_stores` does (the first chunk
    that differs is named), and on a member that covers other scenarios than member 0."""
    if len(members) < 1:
        raise ValueError("ensemble_files needs at least one store")
    labels = list(names) if names is not None else [f"store {i}" for i in range(len(members))]
    ref = members[0]
    for i, member in enumerate(members[1:], start=1):
        a, b = ref.provenance, member.provenance
        if (a.dataset, a.split) != (b.dataset, b.split):
            raise ValueError(f"{labels[i]} is {b.dataset}/{b.split}, {labels[0]} is "
                             f"{a.dataset}/{a.split}: cannot ensemble different splits")
        if (member.num_modes, member.num_steps) != (ref.num_modes, ref.num_steps):
            raise ValueError(f"{labels[i]} has [K, T] = [{member.num_modes}, "
                             f"{member.num_steps}], {labels[0]} has [{ref.num_modes}, "
                             f"{ref.num_steps}]")
    ref_scenarios = ref.scenarios()
    for i, member in enumerate(members[1:], start=1):
        theirs = member.scenarios()
        if not np.array_equal(theirs, ref_scenarios):
            diff = np.setxor1d(theirs, ref_scenarios)
            raise ValueError(f"{labels[i]} covers other scenarios than {labels[0]} "
                             f"({len(diff)} differ, e.g. {diff[:3].tolist()})")
    feats = "endpoint" if features == "endpoints" else features
    rows_total = (ref.num_rows if isinstance(ref, StoreReader) else len(ref))
    total = len(ref_scenarios) if multi_world else rows_total
    cursors = [m.cursor() for m in members]
    dropped: dict[str, Any] | None = None
    rows = 0
    # the bar opens after the first chunk, so that a refusal there is the only output
    bar: tqdm | None = None
    broken_probs = [0] * len(members)  # rows read as broken (non-finite probabilities)
    with StoreWriter(out, ensemble_provenance([m.provenance for m in members], k, feats, init,
                                              seed, multi_world, reference_model, None),
                     k, ref.num_steps, coordinates) as writer:
        while (first := cursors[0].next_chunk(chunk_scenarios)) is not None:
            last = str(first.scenario_ids[-1])
            chunk = [first] + [c.through(last) for c in cursors[1:]]
            for i, member in enumerate(chunk):
                broken_probs[i] += int(member.provenance.extra.get("non_finite_probs_rows", 0))
            part = ensemble_stores(chunk, k=k, features=feats, init=init, seed=seed,
                                   multi_world=multi_world, reference_model=reference_model,
                                   drop_non_finite=drop_non_finite, names=labels)
            if bar is None:
                bar = tqdm(total=total, desc="ensemble",
                           unit="scenarios" if multi_world else "tracks", disable=not progress)
            bar.update(len(part.scenarios()) if multi_world else len(part))
            writer.append(part)
            rows += len(part)
            if drop_non_finite:
                got = part.provenance.extra["dropped_non_finite"]
                if dropped is None:
                    dropped = {key: 0 for key in got} | {"by_member": [0] * len(members)}
                for key, value in got.items():
                    dropped[key] = ([a + b for a, b in zip(dropped[key], value, strict=True)]
                                    if key == "by_member" else dropped[key] + value)
        if bar is not None:
            bar.close()
        for i, cursor in enumerate(cursors[1:], start=1):
            left = cursor.rest()
            if len(left):
                raise ValueError(f"{labels[i]} has rows after the last scenario of "
                                 f"{labels[0]} (scenario {left.scenario_ids[0]})")
        if drop_non_finite and dropped is None:
            dropped = {"candidates": 0, "modes": 0, "tracks": 0, "scenarios": 0,
                       "by_member": [0] * len(members)}
        provs = [m.provenance if not n else Provenance(**{**m.provenance.to_dict(), "extra": {
            **m.provenance.extra, "non_finite_probs_rows": n}})
            for m, n in zip(members, broken_probs, strict=True)]
        prov = ensemble_provenance(provs, k, feats, init, seed, multi_world, reference_model,
                                   dropped)
        path = writer.close(prov)
    return path, prov, rows


__all__ = ["ensemble_files", "ensemble_provenance", "ensemble_stores"]
