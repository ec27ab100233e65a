"""AV1 EvalAI h5: the layout of argoverse-api's ``generate_forecasting_h5`` (reference 6.1).

One dataset ``argoverse_forecasting`` (gzip level 9), a float64 array ``[S * K * 30, 4]`` with
one row per waypoint ``[seq_id, x, y, prob]``: sequences one after the other (here in ascending
integer id), each trajectory's 30 waypoints consecutive (trajectory-major), its probability
repeated on all 30 rows. As in the reference writer, x and y pass through float32 (the stored
value is ``float64(float32(x))``); seq ids and probabilities are stored exactly.

Probabilities are written untouched. ``prob_edit=True`` applies DGFNet's test-time post-editing
(`dgfnet_prob_edit`, opt-in: it is a leaderboard trick, not part of the model). Unlike the
reference (which takes an output *folder* and appends ``<filename>.h5``), `write_av1` writes
exactly the given file.
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from trajbench.evaluation.store import PredictionStore
from trajbench.io import durable_replace, temp_path
from trajbench.submission.check import HORIZON, SubmissionPlan

DATASET = "argoverse_forecasting"
STEPS = HORIZON["av1"]


def dgfnet_prob_edit(probs: np.ndarray) -> np.ndarray:
    """DGFNet test.py's hand-made edit of one ``[6]`` probability vector, on the raw slots.

    1. for i = 0..5 in turn, if p_i < 0.1: p_0 += p_i, then p_i = 0 (for i = 0 this doubles and
       then zeroes slot 0, losing its mass: kept as in the reference);
    2. if p_0 > 0.45: p_0 += p_3 + p_4 + p_5 and those slots become 0;
    3. if p_0 > 0.6: p = (1, 0, 0, 0, 0, 0).

    The result need not sum to 1 (the server renormalises the top K).
    """
    p = np.array(probs, dtype=np.float64)
    if p.shape != (6,):
        raise ValueError(f"the DGFNet probability edit needs 6 modes, got shape {p.shape}")
    for i in range(6):
        if p[i] < 0.1:
            p[0] += p[i]
            p[i] = 0.0
    if p[0] > 0.45:
        p[0] += p[3:].sum()
        p[3:] = 0.0
    if p[0] > 0.6:
        p = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    return p


def av1_rows(store: PredictionStore, plan: SubmissionPlan,
             prob_edit: bool = False) -> np.ndarray:
    """The ``[S * K * 30, 4]`` float64 table of the plan's rows, ascending sequence id."""
    rows = plan.rows[np.argsort([int(s) for s in store.scenario_ids[plan.rows]], kind="stable")]
    k, t = store.num_modes, store.num_steps
    probs = store.probs[rows]
    if prob_edit:
        probs = np.stack([dgfnet_prob_edit(p) for p in probs]) if len(probs) else probs
    out = np.empty((len(rows), k, t, 4), dtype=np.float64)
    out[..., 0] = np.asarray([int(s) for s in store.scenario_ids[rows]],
                             dtype=np.float64)[:, None, None]
    out[..., 1:3] = store.trajs[rows].astype(np.float32).astype(np.float64)
    out[..., 3] = probs[:, :, None]
    return out.reshape(-1, 4)


def write_av1(store: PredictionStore, plan: SubmissionPlan, out: str | Path,
              prob_edit: bool = False) -> list[str]:
    """Write the plan's focal rows as an AV1 EvalAI h5 at `out` (atomic); returns notes."""
    data = av1_rows(store, plan, prob_edit)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(out)
    try:
        with h5py.File(tmp, "w") as f:
            f.create_dataset(DATASET, data=data, compression="gzip", compression_opts=9)
        durable_replace(tmp, out)
    finally:
        if tmp.exists():
            os.unlink(tmp)
    notes = list(plan.notes)
    if prob_edit:
        notes.append("probabilities post-edited with DGFNet's test-time rules (--av1-prob-edit)")
    return notes


def read_av1(path: str | Path, steps: int = STEPS) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """sequence id -> (trajectories ``[n, 30, 2]``, probabilities ``[n]``) of an AV1 h5.

    Without a probability column the probabilities are NaN. Raises ``ValueError`` on a file
    that does not have the layout (dataset name, columns, 30 rows per trajectory, one id and
    one probability per trajectory).
    """
    path = Path(path)
    with h5py.File(path, "r") as f:
        if DATASET not in f:
            raise ValueError(f"{path}: no dataset {DATASET!r} (has {list(f)})")
        data = np.asarray(f[DATASET][()], dtype=np.float64)
    if data.ndim != 2 or data.shape[1] not in (3, 4) or len(data) % steps:
        raise ValueError(f"{path}: {DATASET} is {data.shape}, expected [n * {steps}, 3 or 4]")
    traj = data.reshape(-1, steps, data.shape[1])
    ids, probs = traj[:, :, 0], traj[:, :, 3] if data.shape[1] == 4 else None
    if np.any(ids != ids[:, :1]) or (probs is not None and np.any(probs != probs[:, :1])):
        raise ValueError(f"{path}: a trajectory's {steps} rows disagree on id or probability")
    out: dict[int, tuple[list, list]] = {}
    for i, seq in enumerate(ids[:, 0].astype(np.int64).tolist()):
        trajs, ps = out.setdefault(seq, ([], []))
        trajs.append(traj[i, :, 1:3])
        ps.append(np.nan if probs is None else probs[i, 0])
    return {s: (np.stack(t), np.asarray(p)) for s, (t, p) in out.items()}
